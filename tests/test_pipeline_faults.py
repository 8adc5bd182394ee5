"""Faults that shell and cron use bring: SIGKILL at random moments, two pipelines at once, one edited byte."""

from __future__ import annotations

import random
import signal
import time
from pathlib import Path

import pytest
from pipeline_data import CSV, copy_store, midle, small_study, spawn
from typer.testing import CliRunner

from midle_cli.artifacts import Store, inspect
from midle_cli.artifacts.manifest import MANIFEST
from midle_cli.artifacts.store import KINDS
from midle_cli.cli import app


def visible(store: Path) -> dict[str, set[str]]:
    """{kind: ids} of the folders a reader sees; each must be a complete artifact."""
    st = Store(store)
    out = {k: set(st.ids(k)) for k in KINDS}
    for kind, ids in out.items():
        for id in ids:
            assert (store / kind / id / MANIFEST).is_file(), f"{kind}/{id} has no manifest"
    return out


def assert_store_verifies(store: Path) -> int:
    checked, problems = inspect.verify(Store(store), None, None)
    assert problems == [], problems
    return len(checked)


# ---- SIGKILL -------------------------------------------------------------------------------
def stage_commands(study: tuple[Path, Path, dict]) -> dict[str, list[str]]:
    """One command per stage, each reading the study store's artifacts by id and making a new artifact."""
    ids = {s["step"]: s["id"] for s in study[2]["steps"]}
    teach = ["--timesteps", "4096", "--n-envs", "8", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64"]
    return {
        "simulate": ["simulate", "--episodes", "2000", "--steps", "20", "--seed", "7"],
        "ingest": ["ingest", str(CSV / "arm_study.csv"), "--task", "robot-arm", "--mapping", str(CSV / "mapping.toml"), "--fps", "10"],
        "fit": ["fit", "--demos", ids["simulate"], "--epochs", "12"],
        "teach": ["teach", "--model", ids["fit"], "--baseline", "active-teach", "--seed", "3", *teach],
        "evaluate": ["evaluate", "--policy", ids["teach active-teach"], "--policy", ids["teach oracle"], "--seeds", "4", "--episodes", "20",
                     "--workers", "1"],
        "report": ["report", "--evaluation", ids["evaluate"], "--model", ids["fit"], "--demos", ids["simulate"], "--format", "md,html"],
    }


def kill_trial(store: Path, args: list[str], after: float) -> bool:
    """Start `midle ARGS`, SIGKILL it ``after`` seconds in; True when it had already finished."""
    proc = spawn(*args, "--store", str(store))
    deadline = time.monotonic() + after
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    finished = proc.poll() is not None
    if not finished:
        proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert not finished or proc.returncode == 0, err
    return finished


def kill_at_progress(store: Path, args: list[str], lines: int) -> bool:
    """Start `midle ARGS`, SIGKILL it once the pipeline log has ``lines`` more progress lines; True when it was killed.

    The kill follows the run's own progress (an epoch done), not the clock, so a slow or fast machine hits the same phase.
    """
    log = store / "logs" / "pipeline.log"
    progress = lambda: log.read_text().count(", elapsed ") if log.exists() else 0  # noqa: E731
    target = progress() + lines
    proc = spawn(*args, "--store", str(store))
    while proc.poll() is None and progress() < target:
        time.sleep(0.02)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert killed or proc.returncode == 0, err
    return killed


def check_after_kill(store: Path, args: list[str], before: dict[str, set[str]]) -> None:
    """Nothing half-written is visible, the store verifies, and running the command again completes."""
    after = visible(store)
    assert all(after[k] >= before[k] for k in KINDS)
    assert_store_verifies(store)
    done = spawn(*args, "--store", str(store), "--json")
    out, err = done.communicate()
    assert done.returncode == 0, err
    assert_store_verifies(store)


@pytest.mark.slow
def test_sigkill_of_every_stage_at_random_moments(study_store, tmp_path: Path) -> None:
    rng = random.Random(8)
    trials = []
    for stage, args in stage_commands(study_store).items():
        calibrate = copy_store(study_store[1], tmp_path / f"{stage}-full")
        t0 = time.monotonic()
        assert kill_trial(calibrate, args, 600)
        full = time.monotonic() - t0
        for trial in range(2):
            store = copy_store(study_store[1], tmp_path / f"{stage}-{trial}")
            before = visible(store)
            after = rng.uniform(*((0.3, 0.85), (0.85, 1.0))[trial]) * full  # the second trial aims at the writing, near the end
            finished = kill_trial(store, args, after)
            trials.append((stage, round(after, 2), round(full, 2), finished))
            check_after_kill(store, args, before)
    print("sigkill trials (stage, killed at s, full run s, had finished):", trials)
    assert len(trials) >= 12 and sum(not t[3] for t in trials) >= 10


@pytest.mark.slow  # over 10 s on 2 cores
def test_sigkill_of_a_pipeline_at_random_moments_then_the_next_run_completes(tmp_path: Path) -> None:
    rng = random.Random(3)
    study, store = small_study(tmp_path, stages=("simulate", "fit", "report"), epochs=15), tmp_path / "store"
    args = ["pipeline", "--config", str(study)]
    killed = []
    for _ in range(2):
        before = visible(store) if store.exists() else {k: set() for k in KINDS}
        lines = rng.randint(1, 12)  # of the fit's 15 epoch lines
        killed.append((lines, kill_at_progress(store, args, lines)))
        if store.exists():
            assert all(v >= before[k] for k, v in visible(store).items())
            assert_store_verifies(store)
    code, out, err = midle(*args, "--store", str(store))
    assert code == 0, err
    assert [s["step"] for s in out["steps"]] == ["simulate", "fit", "report"] and assert_store_verifies(store) == 3
    assert all(k for _, k in killed), killed


# ---- two at once ---------------------------------------------------------------------------
@pytest.mark.parametrize("wait", [pytest.param("0", marks=pytest.mark.slow), pytest.param("120", marks=pytest.mark.slow)])
def test_two_pipelines_started_together_exit_with_documented_codes(tmp_path: Path, wait: str) -> None:
    study, store = small_study(tmp_path, stages=("simulate", "fit", "report"), epochs=4), tmp_path / "store"
    procs = [spawn("pipeline", "--config", str(study), "--store", str(store), "--wait", wait, "--json") for _ in range(2)]
    results = [(*p.communicate(), p.returncode) for p in procs]
    codes = sorted(code for _, _, code in results)
    if wait == "0":  # the second is turned away at once (or, had the first already finished, finds it all up to date)
        assert codes in ([0, 4], [0, 0]), results
    else:  # the second waits for the first, then finds every stage up to date
        assert codes == [0, 0], results
    for _, err, code in results:
        assert code == 0 or ("is busy: another `midle pipeline`" in err and err.count("\n") == 1)
    assert {k: len(v) for k, v in visible(store).items()} == {"demos": 1, "model": 1, "policy": 0, "evaluation": 0, "report": 1,
                                                             "predictions": 0, "paper": 0}
    assert assert_store_verifies(store) == 3
    if codes == [0, 0]:
        log = (store / "logs/pipeline.log").read_text()
        assert log.count("everything up to date") == 1 and log.count("ran 3 of 3 step(s)") == 1


# ---- one edited byte -----------------------------------------------------------------------
EDITS = [("demos", "data/chunk-000/file-000.parquet", ["fit", "--demos"]), ("demos", MANIFEST, ["fit", "--demos"]),
         ("model", "weights.pt", ["teach", "--baseline", "oracle", "--model"]), ("model", "curve.parquet", ["report", "--model"]),
         ("policy", "policy.pt", ["evaluate", "--policy"]), ("evaluation", "steps.parquet", ["report", "--evaluation"]),
         ("report", "stats.json", None)]


@pytest.mark.parametrize(("kind", "name", "reader"), EDITS, ids=[f"{k}:{n}" for k, n, _ in EDITS])
def test_one_edited_byte_fails_verify_and_every_reader_with_exit_4_naming_the_file(study_store, tmp_path: Path, kind: str, name: str,
                                                                                  reader: list[str] | None) -> None:
    study, source, out = study_store
    store = copy_store(source, tmp_path / "store")
    id = next(s["id"] for s in out["steps"] if s["kind"] == kind)
    file = store / kind / id / name
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0x01
    file.write_bytes(bytes(data))
    checked = CliRunner().invoke(app, ["verify", "--store", str(store)])
    assert checked.exit_code == 4 and str(file) in checked.stderr and "Traceback" not in checked.stderr
    if reader is not None:
        code, _, err = midle(*reader, id, "--store", str(store))
        assert code == 4 and str(file) in err and err.count("\n") == 1, err
    code, result, err = midle("pipeline", "--config", str(study), "--store", str(store))
    assert code == 4 and str(file) in err and "pipeline stopped at stage" in err and err.count("\n") == 1
    assert result["error"]["exit_code"] == 4


def test_every_file_of_every_artifact_is_guarded_by_verify(study_store, tmp_path: Path) -> None:
    store = copy_store(study_store[1], tmp_path / "store")
    files = sorted(p for kind in KINDS for p in (store / kind).rglob("*") if p.is_file() and p.name != "latest")
    assert len(files) >= 20 and {p.relative_to(store).parts[0] for p in files} == set(KINDS) - {"predictions", "paper"}  # no chain predicts; no paper
    for file in files:
        original = file.read_bytes()
        edited = bytearray(original)
        edited[len(edited) // 2] ^= 0x01
        file.write_bytes(bytes(edited))
        checked = CliRunner().invoke(app, ["verify", "--store", str(store)])
        assert checked.exit_code == 4 and str(file) in checked.stderr, file
        file.write_bytes(original)
    assert CliRunner().invoke(app, ["verify", "--store", str(store)]).exit_code == 0
