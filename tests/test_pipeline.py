"""`midle pipeline`: study files, chains fed by id, the plan of --dry-run, a failing stage, and the lock."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest
from conftest import snapshot
from pipeline_data import midle, small_chain, small_study
from studies import Chain, write_study

from midle_cli.artifacts import Store
from midle_cli.artifacts.pipeline_lock import pipeline_lock
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.pipeline.log import ProgressLines, open_log


def steps(out: dict) -> dict[str, dict]:
    return {s["step"]: s for s in out["steps"]}


def test_a_run_feeds_each_stage_the_ids_of_the_one_before(study_store) -> None:
    _, store, out = study_store
    by = steps(out)
    assert list(by) == ["simulate", "fit", "teach active-teach", "teach oracle", "evaluate", "report"]
    assert {s["status"] for s in out["steps"]} == {"ran"} and not out["up_to_date"] and out["error"] is None
    st = Store(store)
    inputs = lambda kind, step: {i["role"]: i["id"] for i in st.find(kind, by[step]["id"]).manifest["inputs"]}  # noqa: E731
    assert inputs("model", "fit") == {"demos": by["simulate"]["id"]}
    assert inputs("policy", "teach oracle") == {"model": by["fit"]["id"]}
    assert inputs("evaluation", "evaluate") == {"active-teach": by["teach active-teach"]["id"], "oracle": by["teach oracle"]["id"]}
    assert inputs("report", "report") == {"evaluation": by["evaluate"]["id"], "model": by["fit"]["id"], "demos": by["simulate"]["id"]}
    assert out["reports"] == {"lander": by["report"]["path"]} and by["report"]["path"].endswith("stats.json")
    log = (store / "logs/pipeline.log").read_text().splitlines()
    assert len([line for line in log if " ran: " in line]) == 6 and all(line[:4].isdigit() and line[19] == "Z" for line in log)
    fit_lines = [line.split(" INFO ")[1] for line in log if " INFO fit: epoch " in line]
    assert [re.sub(r" train .*", "", line) for line in fit_lines] == ["fit: epoch 0", "fit: epoch 1", "fit: epoch 2"]
    assert all(re.search(r"\(\d/2, elapsed (\d+m)?\d+s, ETA (\d+m)?\d+s\)$", line) for line in fit_lines[1:]), fit_lines
    # the two teach steps run side by side, each writing its own PPO lines into the same log
    teach_lines = [re.sub(r" (mean|no) .*", "", line.split(" INFO ")[1]) for line in log if ": update " in line]
    for b in ("active-teach", "oracle"):
        assert [line for line in teach_lines if line.startswith(f"teach {b}:")] == [f"teach {b}: update {k}/2" for k in (1, 2)], teach_lines
    assert len(teach_lines) == 4 and any("side by side in 2 processes" in line for line in log)


def test_progress_lines_give_elapsed_time_and_an_eta_from_the_rate_so_far() -> None:
    now = iter([100.0, 130.0, 190.0])
    written: list[str] = []
    lines = ProgressLines("fit", written.append, clock=lambda: next(now))
    lines(2, 10)  # a bar step: no line
    lines(3, 10, "epoch 3 train 1.5")
    lines(10, 10, "epoch 10 train 1.9")
    assert written == ["fit: epoch 3 train 1.5 (3/10, elapsed 30s, ETA 1m10s)", "fit: epoch 10 train 1.9 (10/10, elapsed 1m30s, ETA 0s)"]


def test_second_run_is_up_to_date_and_the_plan_names_the_same_ids(study_store) -> None:
    study, store, first = study_store
    before = snapshot(store / "report")
    code, plan, _ = midle("pipeline", "--config", str(study), "--store", str(store), "--dry-run")
    assert code == 0 and plan["dry_run"] and plan["up_to_date"]
    assert [(s["step"], s["id"]) for s in plan["steps"]] == [(s["step"], s["id"]) for s in first["steps"]]
    code, again, _ = midle("pipeline", "--config", str(study), "--store", str(store))
    assert code == 0 and again["up_to_date"] and {s["status"] for s in again["steps"]} == {"up to date"}
    assert [s["id"] for s in again["steps"]] == [s["id"] for s in first["steps"]]
    assert snapshot(store / "report") == before


def test_the_pipeline_and_hand_run_stages_share_artifacts(study_store) -> None:
    _, store, first = study_store
    by = steps(first)
    code, out, _ = midle("simulate", "--task", "lunar-lander", "--episodes", "10", "--steps", "8", "--store", str(store))
    assert code == 0 and out["up_to_date"] and out["artifact"]["id"] == by["simulate"]["id"]
    code, out, _ = midle("fit", "--demos", by["simulate"]["id"], "--epochs", "2", "--store", str(store))
    assert code == 0 and out["up_to_date"] and out["artifact"]["id"] == by["fit"]["id"]


def test_dry_run_on_an_empty_store_writes_nothing(tmp_path: Path) -> None:
    study, store = small_study(tmp_path), tmp_path / "store"
    code, plan, _ = midle("pipeline", "--config", str(study), "--store", str(store), "--dry-run")
    assert code == 0 and not store.exists()
    assert [s["status"] for s in plan["steps"]] == ["would run"] * 6
    assert plan["steps"][0]["id"] is not None and [s["id"] for s in plan["steps"][1:]] == [None] * 5


def test_dry_run_after_a_partial_run_shows_where_work_starts(study_store, tmp_path: Path) -> None:
    study, store, first = study_store
    longer = small_study(tmp_path, epochs=3)  # fit changes: simulate stays up to date, everything after would run
    code, plan, _ = midle("pipeline", "--config", str(longer), "--store", str(store), "--dry-run")
    assert code == 0 and [s["status"] for s in plan["steps"]] == ["up to date"] + ["would run"] * 5
    assert plan["steps"][1]["id"] not in {s["id"] for s in first["steps"]} and not plan["up_to_date"]


def test_a_failing_stage_stops_the_chain_with_its_exit_code_and_name(tmp_path: Path) -> None:
    chain = small_chain(("simulate", "fit", "report")).set(fit={"episodes_where": ["participant=nobody"]})
    study = write_study(tmp_path, [chain], name="small")
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "store"))
    assert code == 3 and "pipeline stopped at stage fit of chain 'lander' (exit 3)" in err and "no episode matches" in err
    assert [(s["step"], s["status"]) for s in out["steps"]] == [("simulate", "ran"), ("fit", "failed")]
    assert out["error"]["stage"] == "fit" and out["error"]["exit_code"] == 3 and Store(tmp_path / "store").ids("model") == []


def test_a_plan_that_cannot_be_made_names_the_stage_in_one_line_and_writes_nothing(tmp_path: Path) -> None:
    study = write_study(tmp_path, [Chain("logs", ("ingest", "fit"), task="robot-arm", paths=[tmp_path / "none.csv"])])
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "store"), "--dry-run")
    assert code == 2 and err.count("\n") == 1 and "pipeline stopped at stage ingest of chain 'logs' (exit 2): input" in err
    assert [(s["step"], s["status"]) for s in out["steps"]] == [("ingest", "failed")] and not (tmp_path / "store").exists()


# raw text, not tests/studies.py: each is a study the loader must refuse (bad TOML, a bad key, value or shape), written
# exactly as a user might get it wrong
BAD_STUDIES = [
    ("[[chain]]\nname = 'a'\nstages = ['fit']\ntask = 'lunar-lander'", "stages must start with simulate or ingest"),
    ("[[chain]]\nstages = ['simulate', 'evaluate']\ntask = 'lunar-lander'", "evaluate needs teach"),
    ("[[chain]]\nstages = ['simulate', 'report', 'fit']\ntask = 'lunar-lander'", "in that order"),
    ("[[chain]]\nstages = ['ingest', 'fit']\ntask = 'robot-arm'", "needs exactly one of paths"),
    ("[[chain]]\nstages = ['simulate', 'fit']\ntask = 'lunar-lander'\n[chain.fit]\nepoch = 3", "unknown setting 'fit.epoch'; valid keys: fit.task"),
    ("[[chain]]\nstages = ['simulate', 'fit']\ntask = 'lunar-lander'\n[chain.fit]\nepochs = 'many'", "fit.epochs: expected an integer"),
    ("[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'\n[chain.simulate]\nepisodes = 0", "simulate.episodes must be >= 1, got 0"),
    ("[[chain]]\nstages = ['simulate']\ntask = 'moon'", "unknown task 'moon'"),
    ("[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'\nbaselines = ['static-assist']", "baselines for task lunar-lander"),
    ("[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'\nlearners = 'x'", "unknown key 'learners'; valid keys: name, stages"),
    ("[[chain]]\nname = 'a'\nstages = ['simulate']\ntask = 'lunar-lander'\n[[chain]]\nname = 'a'\nstages = ['simulate']\ntask = 'robot-arm'",
     "chain name 'a' is used twice"),
    ("[study]\nname = 'x'", "has no \\[\\[chain\\]\\]"),
    ("[chains]\nx = 1", "unknown table 'chains'"),
    ("[[chain]\n", "is not valid TOML"),
    ("study = 5\n[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'", "'study' must be a \\[study\\] table"),
    ("[study]\nstore = 5\n[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'", "store must be a folder path"),
    ("chain = [5]", "chain 1 must be a \\[\\[chain\\]\\] table"),
    ("[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'\nsimulate = 5", "'simulate' must be a \\[chain.simulate\\] table"),
    ("[[chain]]\nstages = ['ingest']\ntask = 'robot-arm'\npaths = 'a.csv'", "paths must be a list of strings"),
    ("[[chain]]\nstages = ['ingest']\ntask = 'robot-arm'\npaths = [5]", "paths must be a list of strings"),
    ("[[chain]]\nstages = ['ingest']\ntask = 'robot-arm'\nwatch_dir = 5", "watch_dir must be a folder path"),
    ("[[chain]]\nstages = ['simulate']\ntask = 'lunar-lander'\nbaselines = 'oracle'", "baselines must be a list of strings"),
]


@pytest.mark.parametrize(("text", "message"), BAD_STUDIES, ids=[m for _, m in BAD_STUDIES])
def test_a_bad_study_file_is_a_usage_error_naming_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "study.toml"
    path.write_text(text)
    code, _, err = midle("pipeline", "--config", str(path), "--store", str(tmp_path / "store"))
    assert code == 2 and err.count("\n") == 1 and str(path) in err and "Traceback" not in err
    assert re.search(message, err), err
    assert not (tmp_path / "store").exists()


def test_a_missing_study_file_names_the_fix(tmp_path: Path) -> None:
    code, _, err = midle("pipeline", "--config", str(tmp_path / "none.toml"))
    assert code == 2 and "does not exist; fix: give --config FILE" in err


def test_a_second_pipeline_is_turned_away_or_waits_for_the_lock(tmp_path: Path) -> None:
    study, store = small_study(tmp_path, stages=("simulate",)), tmp_path / "store"
    with pipeline_lock(store, 0):
        code, _, err = midle("pipeline", "--config", str(study), "--store", str(store))
        assert code == 4 and f"store {store} is busy" in err and "--wait SECONDS" in err and "pid " in err
        t0 = time.monotonic()
        code, _, err = midle("pipeline", "--config", str(study), "--store", str(store), "--wait", "0.5")
        assert code == 4 and "waited 0.5 s" in err and time.monotonic() - t0 >= 0.5
    assert Store(store).ids("demos") == []
    log = (store / "logs/pipeline.log").read_text()
    assert log.count("did not start: store") == 2
    code, out, _ = midle("pipeline", "--config", str(study), "--store", str(store), "--wait", "5")
    assert code == 0 and out["steps"][0]["status"] == "ran"


def test_json_is_one_object_with_every_step(study_store) -> None:
    study, store, _ = study_store
    code, out, _ = midle("pipeline", "--config", str(study), "--store", str(store))
    assert code == 0 and set(out) == {"study", "name", "store", "dry_run", "up_to_date", "seconds", "steps", "reports", "paper",
                                     "error"}
    assert json.loads(json.dumps(out)) == out and out["store"] == str(store) and out["name"] == "small"
    assert len(out["steps"]) == 6 and all(set(s) >= {"chain", "step", "kind", "status", "id", "path", "seconds"} for s in out["steps"])


def test_a_default_log_the_store_cannot_hold_is_the_stores_error_and_a_given_one_a_usage_error(tmp_path: Path) -> None:
    root = tmp_path / "store"
    root.write_text("")  # a file where the store's folder would be: its logs/ cannot be made
    with pytest.raises(ArtifactError, match=r"^cannot write to store .*/store: .*/store/logs: Not a directory; nothing was published; "
                                            r"fix: give a writable folder with --store or MIDLE_STORE, or move the file that stands in its way$"):
        with open_log(root, None, terminal=False):
            pass
    with pytest.raises(UsageError, match=r"^cannot write the log file .*/store/x.log \(File exists\); fix: give --log-file a writable file$"):
        with open_log(tmp_path, root / "x.log", terminal=False):
            pass
