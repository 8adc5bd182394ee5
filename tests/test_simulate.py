"""`midle simulate` through the CLI: the artifact, determinism, up-to-date runs and bad input."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import snapshot

from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.learners import Learner, learner_config
from midle_cli.rollout import rollout
from midle_cli.tasks.robot_arm import RobotArm
from midle_cli.teaching.robots import PassiveRobot

SMALL = ("--episodes", "6", "--steps", "8")


def run_json(cli, *args: str) -> dict:
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def test_artifact_reads_back_with_plain_pyarrow(cli, store: Path) -> None:
    out = run_json(cli, "simulate", *SMALL, "--store", str(store))
    folder = Path(out["artifact"]["path"])
    frames = pq.read_table(folder / "data/chunk-000/file-000.parquet")
    info = json.loads((folder / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 48 and info["total_episodes"] == 6
    # meta/info.json features describe the Parquet schema exactly
    assert set(info["features"]) == set(frames.column_names)
    for name, feature in info["features"].items():
        column = frames.schema.field(name).type
        if feature["names"] is None or feature["shape"] == [1]:  # a vector of one entry is a scalar, as LeRobot stores shape [1]
            assert str(column) in {"int64", "float", "bool"}, name
        else:
            assert column.list_size == feature["shape"][0] and len(feature["names"]) == feature["shape"][0]
    df = frames.to_pandas()
    assert list(df["index"]) == list(range(48))
    assert list(df["episode_index"]) == [e for e in range(6) for _ in range(8)]
    assert list(df["frame_index"]) == list(range(8)) * 6
    assert df["next.done"].sum() == 6 and bool(df["next.done"].iloc[7])
    assert np.allclose(df["timestamp"], df["frame_index"] * 0.2)
    # the executed command is the shared-control blend u = 0.5 uR + 0.5 uH
    u, u_h, u_r = (np.stack(df[c].to_numpy()) for c in ("action.executed", "action", "assist.action"))
    assert np.allclose(u, 0.5 * u_r + 0.5 * u_h, atol=1e-6)
    # x_{t+1} of a frame is x_t of the next frame in its episode
    x, x_next = np.stack(df["observation.state"].to_numpy()), np.stack(df["observation.next_state"].to_numpy())
    same_episode = df["episode_index"].to_numpy()[1:] == df["episode_index"].to_numpy()[:-1]
    assert np.array_equal(x_next[:-1][same_episode], x[1:][same_episode])
    episodes = pq.read_table(folder / "meta/episodes/chunk-000/file-000.parquet").to_pandas()
    assert list(episodes["length"]) == [8] * 6 and list(episodes["dataset_from_index"]) == list(range(0, 48, 8))
    assert set(episodes["learner"]) == {"prediction-error"} and list(episodes["theta_star"].iloc[0]) == [0.5]
    theta = df["learner.theta"].to_numpy(dtype=np.float64)[:, None]  # the lander's theta has one entry: a scalar column
    assert np.allclose(np.stack(episodes["theta_0"].to_numpy()), theta[df["frame_index"] == 0], atol=1e-6)
    assert demos_io.read(folder).num_frames == 48


def test_same_seed_same_id_and_bytes_and_a_second_run_is_up_to_date(cli, tmp_path: Path) -> None:
    a = run_json(cli, "simulate", *SMALL, "--seed", "3", "--store", str(tmp_path / "a"))
    b = run_json(cli, "simulate", *SMALL, "--seed", "3", "--store", str(tmp_path / "b"))
    assert a["artifact"]["id"] == b["artifact"]["id"] and not a["up_to_date"]
    files = lambda out: {k: v for k, v in snapshot(Path(out["artifact"]["path"])).items() if k != "manifest.json"}  # noqa: E731
    assert files(a) == files(b)
    again = cli("simulate", *SMALL, "--seed", "3", "--store", str(tmp_path / "a"))
    assert again.exit_code == 0 and "is up to date" in again.stdout
    other = run_json(cli, "simulate", *SMALL, "--seed", "4", "--store", str(tmp_path / "a"))
    assert other["artifact"]["id"] != a["artifact"]["id"]
    forced = run_json(cli, "simulate", *SMALL, "--seed", "3", "--store", str(tmp_path / "a"), "--force")
    assert not forced["up_to_date"] and files(forced) == files(a)


@pytest.mark.parametrize("task", ["robot-arm", "goal-influence", "preference-influence"])
def test_every_task_simulates(cli, store: Path, task: str) -> None:
    out = run_json(cli, "simulate", "--task", task, "--episodes", "3", "--steps", "5", "--store", str(store))
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert data.frames["learner.theta"].shape[1] == len(data.midle["theta_names"])


BAD = [
    (["--task", "lander"], 2, "unknown task 'lander'; valid tasks: lunar-lander"),
    (["--learner", "bayes"], 2, "learner 'bayes' does not apply to task lunar-lander"),
    (["--set", "task.nope=1"], 2, "unknown setting 'task.nope'; valid keys"),
    (["--episodes", "0"], 2, "simulate.episodes must be >= 1, got 0"),
    (["--episodes", "-3"], 2, "simulate.episodes must be >= 1, got -3"),
    (["--steps", "0"], 2, "task.steps must be >= 1, got 0"),
    (["--alpha", "1.5"], 2, "simulate.alpha must be in [0, 1], got 1.5"),
    (["--set", "task.B_0=[0.0,0.0]"], 2, "outside the theta bounds for B_omega"),
    (["--seed", "-1"], 2, "simulate.seed must be in 0..9223372036854775807"),
    (["--seed", "99999999999999999999"], 2, "simulate.seed must be in 0..9223372036854775807"),
    (["--episodes", "99999999999999999999"], 2, "simulate.episodes x task.steps = 99999999999999999999 x 8 frames is more than"),
    (["--episodes", "10000000000"], 2, "frames is more than the 10000000 one run holds in memory"),
    (["--task", "goal-influence", "--set", "task.beta=1e-300"], 3, "goal-influence diverged: observation.state is"),
]


@pytest.mark.parametrize("args, code, message", BAD)
def test_bad_input_is_one_line_with_exit_code_and_leaves_the_store_unchanged(cli, store: Path, args, code, message) -> None:
    run_json(cli, "simulate", *SMALL, "--store", str(store))
    before = snapshot(store)
    result = cli("simulate", *SMALL, *args, "--store", str(store))
    assert result.exit_code == code
    assert message in result.stderr and result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert snapshot(store) == before


def test_config_file_that_is_not_toml(cli, store: Path, tmp_path: Path) -> None:
    bad = tmp_path / "study.toml"
    bad.write_text("this is = = not toml")
    result = cli("simulate", "--config", str(bad), "--store", str(store))
    assert result.exit_code == 2 and "is not valid TOML" in result.stderr and not store.exists()


def test_store_path_that_is_a_file(cli, tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    result = cli("simulate", *SMALL, "--store", str(tmp_path / "f"))
    assert result.exit_code == 2 and "is a file, not a folder" in result.stderr


@pytest.mark.parametrize("target", ["manifest.json", "data/chunk-000/file-000.parquet"])
def test_truncated_or_edited_files_are_exit_4_naming_the_file(cli, store: Path, target: str) -> None:
    out = run_json(cli, "simulate", *SMALL, "--store", str(store))
    path = Path(out["artifact"]["path"]) / target
    path.write_bytes(path.read_bytes()[:-7])
    for args in (["verify"], ["verify", out["artifact"]["id"][:6]], ["simulate", *SMALL]):
        result = cli(*args, "--store", str(store))
        assert result.exit_code == 4, (args, result.stdout, result.stderr)
        assert target in result.stderr


def test_ids_that_match_nothing_or_several(cli, store: Path) -> None:
    first: dict[str, list[str]] = {}
    for seed in range(17):  # 17 ids over 16 hex digits: two of them share their first character
        id = run_json(cli, "simulate", *SMALL, "--seed", str(seed), "--store", str(store))["artifact"]["id"]
        first.setdefault(id[0], []).append(id)
        if len(first[id[0]]) == 2:
            break
    missing = cli("show", "ffffffffff", "--store", str(store))
    assert missing.exit_code == 4 and "no artifact matches 'ffffffffff'" in missing.stderr
    common = os.path.commonprefix(next(ids for ids in first.values() if len(ids) == 2))
    several = cli("show", common, "--kind", "demos", "--store", str(store))
    assert several.exit_code == 4 and "give more characters" in several.stderr


def test_show_prints_manifest_and_lineage(cli, store: Path) -> None:
    out = run_json(cli, "simulate", *SMALL, "--store", str(store))
    shown = run_json(cli, "show", out["artifact"]["id"][:8], "--store", str(store))
    assert shown["manifest"]["id"] == out["artifact"]["id"] and shown["lineage"]["kind"] == "demos"
    listed = run_json(cli, "ls", "--store", str(store))
    assert [a["id"] for a in listed["artifacts"]] == [out["artifact"]["id"]] and listed["artifacts"][0]["latest"]


def _midle(*args: str, store: Path) -> subprocess.Popen:
    env = {**os.environ, "MIDLE_STORE": str(store)}
    return subprocess.Popen([sys.executable, "-m", "midle_cli", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # a whole study or a process of its own: seconds each, `make test-slow`
def test_sigkill_at_random_moments_leaves_a_readable_store(cli, store: Path) -> None:
    # The store exists before the first kill, so each check verifies what a kill left, whatever phase it hit.
    # Only the killed runs are processes of their own; the set-up and the checks run in-process.
    run_json(cli, "simulate", *SMALL, "--store", str(store))
    rng = random.Random(0)
    args = ("simulate", "--episodes", "3000", "--steps", "20")
    for trial in range(3):
        proc = _midle(*args, "--seed", str(trial), store=store)
        time.sleep(rng.uniform(1.0, 4.0))
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        checked = cli("verify", "--store", str(store))
        assert checked.exit_code == 0, checked.stderr
    run_json(cli, "simulate", *SMALL, "--seed", "7", "--store", str(store))
    checked = cli("verify", "--store", str(store))
    assert checked.exit_code == 0, checked.stderr


@pytest.mark.slow  # two whole processes; the default suite keeps tests/test_store.py's concurrent writers of one id
def test_two_runs_at_once_on_one_store(cli, store: Path) -> None:
    procs = [_midle("simulate", "--episodes", "200", store=store) for _ in range(2)]
    outputs = [p.communicate() for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert len(Store(store).ids("demos")) == 1
    checked = cli("verify", "--store", str(store))
    assert checked.exit_code == 0, checked.stderr


def test_policy_passive_learn_equals_the_rollout_with_ur_equal_to_uh(cli, store: Path) -> None:
    out = run_json(cli, "simulate", "--task", "robot-arm", "--policy", "passive-learn", *SMALL, "--seed", "3", "--store", str(store))
    data = demos_io.read(Path(out["artifact"]["path"]))
    task = RobotArm(steps=8)
    g = torch.Generator().manual_seed(3)
    state, theta0 = task.initial(6, g, demo=False)  # a policy's rollouts start as in evaluation
    traj = rollout(task, Learner(task, learner_config(task, None)), PassiveRobot(), state, theta0, 8, 0.5, g)
    assert np.array_equal(data.frames["assist.action"], data.frames["action"])
    assert np.allclose(data.frames["observation.state"], traj.x.reshape(48, 3).numpy().astype(np.float32))
    assert np.allclose(data.frames["learner.theta"], traj.theta.reshape(48, 4).numpy().astype(np.float32))
    assert data.episodes["policy"] == ["passive-learn"] * 6 and out["policy"] == "passive-learn"
    plain = run_json(cli, "simulate", "--task", "robot-arm", *SMALL, "--seed", "3", "--store", str(store))
    assert plain["artifact"]["id"] != out["artifact"]["id"]


def test_an_unknown_robot_is_a_usage_error(cli, store: Path) -> None:
    result = cli("simulate", "--robot", "wobbly", *SMALL, "--store", str(store))
    assert result.exit_code == 2 and "simulate.robot must be one of structured, noise, switching, got 'wobbly'" in result.stderr
    assert snapshot(store) == {}
