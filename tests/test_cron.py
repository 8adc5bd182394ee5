"""The cron path: `ingest --watch-dir` takes only logs not ingested before, and the retraining chain it starts."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pipeline_data import CSV, midle, retrain_study, second_log

from midle_cli.artifacts import Store
from midle_cli.artifacts.manifest import sha256_file


def roles(store: Store, kind: str, id: str) -> dict[str, str]:
    return {i["role"]: i["id"] for i in store.find(kind, id).manifest["inputs"]}


@pytest.mark.slow  # a whole study or a process of its own: seconds each, `make test-slow`
def test_a_new_log_is_ingested_and_retrains_and_nothing_new_exits_0_at_once(tmp_path: Path) -> None:
    incoming, store = tmp_path / "incoming", tmp_path / "store"
    incoming.mkdir()
    args = ("pipeline", "--config", str(retrain_study(tmp_path, incoming)), "--store", str(store))
    code, out, _ = midle(*args)  # nothing was ever dropped: the chain ends at once
    assert code == 0 and out["up_to_date"] and [s["status"] for s in out["steps"]] == ["nothing new"] and Store(store).ids("demos") == []

    shutil.copy(CSV / "arm_study.csv", incoming / "session1.csv")
    code, first, err = midle(*args)
    assert code == 0, err
    assert [s["status"] for s in first["steps"]] == ["ran"] * 5 and first["steps"][0]["summary"]["episodes"] == 4
    st, ids1 = Store(store), [s["id"] for s in first["steps"]]
    assert [r["sha256"] for r in st.find("demos", ids1[0]).manifest["raw_inputs"]] == [sha256_file(incoming / "session1.csv")]

    code, again, _ = midle(*args)  # up to date: every step found its artifact, none ran
    assert code == 0 and again["up_to_date"]
    assert [s["status"] for s in again["steps"]] == ["nothing new"] + ["up to date"] * 4 and [s["id"] for s in again["steps"]] == ids1
    assert "nothing new in" in again["steps"][0]["detail"] and "(1 log(s) already ingested)" in again["steps"][0]["detail"]

    shutil.copy(incoming / "session1.csv", incoming / "renamed.csv")  # same bytes under another name: not new
    second_log(incoming / "session2.csv")
    code, second, err = midle(*args)
    assert code == 0 and [s["status"] for s in second["steps"]] == ["ran"] * 5, err
    demos2, model2, policy2, evaluation2, report2 = (s["id"] for s in second["steps"])
    assert [Path(r["path"]).name for r in st.find("demos", demos2).manifest["raw_inputs"]] == ["session2.csv"]
    assert roles(st, "model", model2) == {"demos": demos2, "init": ids1[1]}  # fine-tuned from the last model
    assert roles(st, "policy", policy2) == {"model": model2} and roles(st, "evaluation", evaluation2) == {"active-teach": policy2}
    assert roles(st, "report", report2) == {"evaluation": evaluation2, "model": model2, "demos": demos2}
    assert "from model " + ids1[1] in second["steps"][1]["detail"]


def test_a_run_cut_short_after_ingest_is_finished_by_the_next_one(tmp_path: Path) -> None:
    incoming, store = tmp_path / "incoming", tmp_path / "store"
    incoming.mkdir()
    shutil.copy(CSV / "arm_study.csv", incoming / "session1.csv")
    ingest = ("ingest", "--watch-dir", str(incoming), "--task", "robot-arm", "--mapping", str(CSV / "mapping.toml"), "--fps", "5",
              "--store", str(store))
    code, out, _ = midle(*ingest)
    assert code == 0 and out["new_logs"] == 1 and out["already_ingested"] == 0 and out["episodes"] == 4
    code, none, _ = midle(*ingest)
    assert code == 0 and none["artifact"] is None and none["up_to_date"] and none["already_ingested"] == 1
    code, run, err = midle("pipeline", "--config", str(retrain_study(tmp_path, incoming)), "--store", str(store))
    assert code == 0, err
    assert [s["status"] for s in run["steps"]] == ["nothing new", "ran", "ran", "ran", "ran"]
    assert run["steps"][0]["id"] == out["artifact"]["id"] and not run["up_to_date"]


def test_watch_dir_errors_are_usage_errors(tmp_path: Path) -> None:
    code, _, err = midle("ingest", "--watch-dir", str(tmp_path / "nowhere"), "--task", "robot-arm", "--store", str(tmp_path / "s"))
    assert code == 2 and "is not a folder; fix: create it" in err
    code, _, err = midle("ingest", str(CSV / "arm_study.csv"), "--watch-dir", str(tmp_path), "--task", "robot-arm", "--store", str(tmp_path / "s"))
    assert code == 2 and "not both" in err


def test_cron_with_nothing_new_exits_0_without_work_and_logs_to_the_store(tmp_path: Path) -> None:
    incoming, store = tmp_path / "incoming", tmp_path / "store"
    incoming.mkdir()
    study = retrain_study(tmp_path, incoming)
    done = subprocess.run([sys.executable, "-m", "midle_cli", "pipeline", "--config", str(study), "--store", str(store)],
                          capture_output=True, text=True, stdin=subprocess.DEVNULL)
    assert done.returncode == 0 and done.stderr == "" and "everything up to date (nothing new to ingest)" in done.stdout
    # nothing new means no stage did any work: no artifact of any kind was written
    assert not [p for p in store.iterdir() if p.name not in ("logs", ".pipeline.lock", ".lock", ".tmp")], sorted(store.iterdir())
    log = (store / "logs/pipeline.log").read_text()
    assert "INFO chain arm: ingest nothing new" in log and log.startswith("20") and "pid " in log
