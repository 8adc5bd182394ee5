"""`midle serve` end to end over loopback: sessions that become demos, equal to simulate --policy, and kill -9 recovery."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from live_data import LANDER_STEPS, LiveStore, serving

from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.schemas import load_schema
from midle_cli.client import Client
from midle_cli.serve.drive import drive

ROOT = Path(__file__).resolve().parents[1]
SERVE_COLUMNS = ("assist.theta_hat", "assist.theta_std", "assist.compute_ms", "assist.watchdog", "assist.paused", "assist.arrival_s")


def test_serve_and_drive_play_three_sessions_that_become_demos_equal_to_simulate_policy(live_store: LiveStore, cli: Any) -> None:
    store = Store(live_store.root)
    with serving(store, policy=live_store.ppo, max_sessions=3) as (url, _, outcome):
        played = drive(url, sessions=3, seed=0)
        result = outcome.get(timeout=120)
    assert result["sessions"] == 3 and result["demos"]["episodes"] == 3
    live = result["demos"]["artifact"]["id"]
    verified = cli("verify", live, "--store", str(live_store.root))
    assert verified.exit_code == 0, verified.stderr
    data = demos_io.read(store.load("demos", live).path)  # validated against the schema on reading
    assert data.episodes["participant"] == ["sim-0", "sim-1", "sim-2"] and data.episodes["outcome"] == ["ended"] * 3
    assert data.episodes["seed"] == [0, 1, 2] and data.episodes["policy"] == [live_store.ppo] * 3
    for i, session in enumerate(played):
        rows = data.frames["episode_index"] == i
        sim = cli("simulate", "--policy", live_store.ppo, "--episodes", "1", "--seed", str(i), "--store", str(live_store.root), "--json")
        ref = demos_io.read(store.load("demos", json.loads(sim.stdout)["artifact"]["id"]).path)
        for column in ("learner.theta", "observation.state", "observation.next_state", "action", "assist.action", "action.executed"):
            assert np.abs(data.frames[column][rows] - ref.frames[column]).max() <= 1e-6, column  # the same theta trajectory
        assert np.abs(data.frames["assist.theta_hat"][rows] - session.theta_hat).max() <= 1e-6
        assert data.episodes["theta_0"][i] == ref.episodes["theta_0"][0]
    fitted = cli("fit", "--demos", live, "--init-from", live_store.model, "--epochs", "1", "--set", "fit.arch=gradient-step",
                 "--set", "fit.start=episode", "--set", "fit.response_episodes=0", "--store", str(live_store.root), "--json")
    assert fitted.exit_code == 0, fitted.stderr
    assert json.loads(fitted.stdout)["artifact"]["kind"] == "model"


def test_the_live_demos_hold_the_schemas_serve_columns_and_the_session_logs(live_store: LiveStore) -> None:
    store = Store(live_store.root)
    with serving(store, policy=live_store.mpc, max_sessions=1) as (url, _, outcome):
        with Client(url, encoding="json") as client:
            client.hello("p07", "active-teaching")
            for t in range(3):
                client.step([0.4 - 0.05 * t, 0.0], [0.1])
            client.pause()
            client.step([0.25, 0.0], [0.1])
            client.end([0.2, 0.0])
        result = outcome.get(timeout=120)
    art = store.load("demos", result["demos"]["artifact"]["id"])
    schema = {c["name"]: c for c in load_schema("demos")["frame_columns"]}
    table = pq.read_table(art.path / "data/chunk-000/file-000.parquet")
    for column in SERVE_COLUMNS:
        assert column in table.column_names and not schema[column]["required"]
        arrow = table.schema.field(column).type
        assert str(arrow.value_type if hasattr(arrow, "value_type") else arrow) == {"float32": "float", "float64": "double"}.get(
            schema[column]["dtype"], schema[column]["dtype"])
    data = demos_io.read(art.path)
    assert "learner.theta" not in data.frames  # a person's truth is unknown
    assert data.frames["assist.paused"].tolist() == [False, False, False, True]
    assert data.frames["observation.next_state"][:, 0].tolist() == np.float32([0.35, 0.3, 0.25, 0.2]).tolist()
    assert (data.frames["assist.compute_ms"] > 0).all() and (np.diff(data.frames["assist.arrival_s"]) >= 0).all()
    assert data.episodes["condition"] == ["active-teaching"] and data.episodes["learner"] == [""] and data.episodes["seed"] == [-1]
    logs = sorted((art.path / "raw/sessions").glob("*.jsonl"))
    assert [p.name for p in logs] == [f"{data.episodes['session'][0]}.jsonl"]
    assert [json.loads(line)["e"] for line in logs[0].read_text().splitlines()] == ["hello", "step", "step", "step", "pause", "step", "end"]


def _serve_process(store: Path, policy: str) -> tuple[subprocess.Popen[str], str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "midle_cli", "serve", "--policy", policy, "--port", "0", "--store", str(store)],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    assert "serving ws://" in line, line + proc.stderr.read()
    return proc, line.split("serving ", 1)[1].strip()


def _wait_for_lines(path: Path, lines: int, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().count("\n") >= lines:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} never held {lines} lines")


@pytest.mark.slow  # over 30 s: a server process killed and recovered, or a study of live sessions
def test_kill_9_mid_session_loses_no_written_frame_and_recover_publishes_it(live_store: LiveStore, cli: Any) -> None:
    proc, url = _serve_process(live_store.root, live_store.ppo)
    try:
        client = Client(url)
        ready = client.hello("p03", "active-teaching")
        xs = [[0.4 - 0.03 * t, 0.01 * t] for t in range(6)]
        answers = [client.step(x, [0.05 * t]) for t, x in enumerate(xs)]
        log = live_store.root / "live" / ready["session"].rsplit("-s", 1)[0] / f"{ready['session']}.jsonl"
        _wait_for_lines(log, 1 + len(xs))  # written (in the page cache) is what a killed process keeps
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    recovered = cli("serve", "--recover", "--store", str(live_store.root), "--json")
    assert recovered.exit_code == 0, recovered.stderr
    (found,) = json.loads(recovered.stdout)["recovered"]
    assert found["frames"] == len(xs) - 1  # the last step never got its next state
    assert cli("verify", found["artifact"]["id"], "--store", str(live_store.root)).exit_code == 0
    data = demos_io.read(Path(found["artifact"]["path"]))
    assert data.episodes["outcome"] == ["interrupted"] and data.episodes["participant"] == ["p03"]
    assert data.frames["observation.state"].tolist() == np.float32(xs[:-1]).tolist()
    assert np.abs(data.frames["assist.theta_hat"] - np.array([a.theta_hat for a in answers[:-1]])).max() <= 1e-6
    again = cli("serve", "--recover", "--store", str(live_store.root), "--json")
    assert json.loads(again.stdout) == {"recovered": []}  # published once


def test_the_next_start_recovers_a_killed_run_first(live_store: LiveStore) -> None:
    from midle_cli.artifacts.session_log import RunFolder

    store = Store(live_store.root)
    dead = RunFolder(store.root)  # a run whose server died: its logs, its lock let go
    _, log = dead.new_log()
    hello = {"e": "hello", "session": "x-s001", "participant": "p", "condition": "", "seed": None, "learner": None,
             "policy": live_store.ppo, "task": json.loads((store.load("policy", live_store.ppo).path / "policy.json").read_text())["task"],
             "alpha": 0.5}
    log.append(hello)
    for t in range(3):
        log.append({"e": "step", "t": t, "x": [0.4, 0.0], "goal": [0.0, 0.0], "u_h": [0.1], "u_r": [0.1], "u": [0.1], "a": [0.0],
                    "theta_hat": [0.5], "theta_std": None, "compute_ms": 1.0, "watchdog": False, "paused": False,
                    "arrival_s": 0.2 * t, "theta": None})
    log.close()
    dead.release()
    with serving(store, policy=live_store.ppo, max_sessions=1) as (url, _, outcome):
        with Client(url) as client:
            client.hello("q")
            client.end()
        result = outcome.get(timeout=120)
    (found,) = result["recovered"]
    assert found["frames"] == 2 and found["episodes"] == 1
    assert result["demos"] is None  # the new run's session had no frame


@pytest.mark.slow  # over 30 s: a server process killed and recovered, or a study of live sessions
def test_a_live_study_of_both_conditions_is_read_by_report_unchanged(live_store: LiveStore, cli: Any) -> None:
    store = Store(live_store.root)
    with serving(store, policy=live_store.ppo, max_sessions=6) as (url, _, outcome):
        for condition in ("active-teaching", "no-teaching"):
            drive(url, sessions=3, seed=0, condition=condition)
        result = outcome.get(timeout=120)
    live = result["demos"]["artifact"]["id"]
    data = demos_io.read(store.load("demos", live).path)
    control = np.repeat(np.asarray(data.episodes["condition"]) == "no-teaching", data.episodes["length"])
    assert control.sum() == 3 * LANDER_STEPS and (data.frames["assist.action"][control] == data.frames["action"][control]).all()  # uR = uH
    assert (data.frames["assist.action"][~control] != data.frames["action"][~control]).any()
    assert "assist.theta_hat" in data.frames  # the robot's belief is recorded in both arms
    reported = cli("report", "--demos", live, "--model", live_store.model, "--format", "json", "--store", str(live_store.root), "--json")
    assert reported.exit_code == 0, reported.stderr
    study = json.loads(reported.stdout)["user_study"]
    assert study["status"] == "analysed" and study["strategies"] == ["active-teaching", "no-teaching"] and study["units"] == 12
