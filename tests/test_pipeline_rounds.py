"""Dyna rounds in a study (`rounds = K`): rollouts of the last f_phi policy, a re-fit on demos and rollouts, teach, evaluate."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from pipeline_data import midle
from studies import FULL, Chain, tiny, write_study

from midle_cli.artifacts import Store, model_io
from midle_cli.artifacts import demos as demos_io

# two rounds of the lunar lander in miniature: 8 demos x 6 steps, 1 epoch, 2 ensemble members, 256 PPO steps, 4 rollouts
ROUNDS = Chain("lander", FULL, task={"name": "lunar-lander", "steps": 6}, seed=0, rounds=2, rollouts=4, settings=tiny())
ROUNDS = ROUNDS.set(fit={"ensemble": 2, "response_episodes": 6}, teach={"n_steps": 16}, report={"formats": ["md", "json"]})


def rounds_study(folder: Path, chain: Chain = ROUNDS, file: str = "study.toml") -> Path:
    return write_study(folder, [chain], name="dyna", file=file)


@pytest.fixture(scope="module")
def rounds_store(tmp_path_factory) -> tuple[Path, Path, dict]:
    folder = tmp_path_factory.mktemp("rounds")
    study = rounds_study(folder)
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(folder / "store"), "--workers", "1")
    assert code == 0, err
    return study, folder / "store", out


def test_a_second_round_rolls_out_the_policy_refits_on_demos_and_rollouts_and_teaches_again(rounds_store) -> None:
    _, store, out = rounds_store
    by = {s["step"]: s for s in out["steps"]}
    assert list(by) == ["simulate", "fit", "teach active-teach", "teach oracle", "evaluate", "simulate round 2", "fit round 2",
                        "teach active-teach round 2", "evaluate round 2", "report"]
    st = Store(store)
    inputs = lambda kind, step: [(i["role"], i["id"]) for i in st.find(kind, by[step]["id"]).manifest["inputs"]]  # noqa: E731
    assert inputs("demos", "simulate round 2") == [("policy", by["teach active-teach"]["id"])]
    rollouts = demos_io.read(st.find("demos", by["simulate round 2"]["id"]).path)
    assert rollouts.num_episodes == 4 and set(rollouts.episodes["policy"]) == {by["teach active-teach"]["id"]}
    assert inputs("model", "fit round 2") == [("demos", by["simulate"]["id"]), ("demos", by["simulate round 2"]["id"]),
                                              ("init", by["fit"]["id"])]
    meta = model_io.read_meta(st.find("model", by["fit round 2"]["id"]).path)
    assert meta["ensemble"]["members"] == 2
    assert len(meta["episodes"]["train"]) + len(meta["episodes"]["validation"]) == 8 + 4  # the demos and the rollouts pooled
    assert inputs("policy", "teach active-teach round 2") == [("model", by["fit round 2"]["id"])]
    assert dict(inputs("evaluation", "evaluate round 2")) == {"active-teach": by["teach active-teach round 2"]["id"],
                                                              "oracle": by["teach oracle"]["id"]}  # Oracle needs no f_phi: kept


def test_the_report_shows_each_rounds_response_and_auc(rounds_store) -> None:
    _, store, out = rounds_store
    by = {s["step"]: s for s in out["steps"]}
    st = Store(store)
    report = st.find("report", by["report"]["id"])
    stats = json.loads((report.path / "stats.json").read_text())
    assert stats["inputs"]["model"] == by["fit round 2"]["id"] and stats["inputs"]["evaluation"] == by["evaluate round 2"]["id"]
    assert [r["round"] for r in stats["rounds"]] == [1, 2]
    for r, (fit_step, eval_step) in zip(stats["rounds"], [("fit", "evaluate"), ("fit round 2", "evaluate round 2")]):
        assert r["model"] == by[fit_step]["id"] and r["evaluation"] == by[eval_step]["id"]
        summary = st.find("evaluation", r["evaluation"]).manifest["summary"]
        assert r["theta_error_auc"] == {b: summary[b]["theta_error_auc"] for b in ("active-teach", "oracle", "passive-learn", "random")}
        assert r["oracle_ratio"] == pytest.approx(summary["active-teach"]["theta_error_auc"] / summary["oracle"]["theta_error_auc"])
        episodes = pd.read_parquet(st.find("evaluation", r["evaluation"]).path / "episodes.parquet")
        oracle = episodes[episodes.baseline == "oracle"].groupby("seed")["theta_error_auc"].mean().to_numpy()
        assert r["oracle_spread"]["seeds"] == len(oracle) and r["oracle_spread"]["std_rel"] == pytest.approx(
            oracle.std(ddof=1) / oracle.mean(), rel=1e-9)
        response = model_io.read_meta(st.find("model", r["model"]).path)["response"]
        assert r["response"] == {"slope": response["slope"], "correlation": response["correlation"]}
    assert stats["rounds"][0]["theta_error_auc"]["oracle"] == stats["rounds"][1]["theta_error_auc"]["oracle"]
    markdown = (report.path / "report.md").read_text()
    assert "## Dyna rounds" in markdown and by["fit round 2"]["id"] in markdown
    roles = {i["role"] for i in report.manifest["inputs"]}
    assert {"round 1 model", "round 1 evaluation", "round 2 model", "round 2 evaluation"} <= roles


def test_a_second_run_of_the_rounds_is_up_to_date_with_the_same_ids(rounds_store) -> None:
    study, store, first = rounds_store
    code, plan, err = midle("pipeline", "--config", str(study), "--store", str(store), "--dry-run")
    assert code == 0, err
    assert plan["up_to_date"] and [(s["step"], s["id"]) for s in plan["steps"]] == [(s["step"], s["id"]) for s in first["steps"]]


@pytest.mark.parametrize("change, message", [
    ({"rounds": 2, "stages": ("simulate", "fit", "report")},
     "rounds = 2 needs stages simulate, fit, teach and evaluate"),
    ({"rounds": 2, "baselines": ["oracle"]},
     "rounds = 2 re-trains a baseline that plans with f_phi (active-teach or learning-assist)"),
    ({"rounds": 0}, "rounds must be an integer in [1, 100], got 0; fix: rounds = 3"),
    ({"rollouts": 5}, "rollouts belongs to chains with rounds > 1"),
])
def test_bad_rounds_are_a_usage_error_naming_the_chain(tmp_path: Path, change: dict[str, Any], message: str) -> None:
    one_round = dataclasses.replace(ROUNDS, rounds=None, rollouts=None)
    study = rounds_study(tmp_path, dataclasses.replace(one_round, **change), file="bad.toml")
    code, _, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "s"), "--dry-run")
    assert code == 2 and f"chain lander: {message}" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_rounds_of_a_planner_roll_out_and_replan_through_each_rounds_model(tmp_path: Path) -> None:
    arm = dataclasses.replace(ROUNDS, task={"name": "robot-arm", "steps": 6}).unset(fit=["ensemble"])
    study = rounds_study(tmp_path, arm.set(teach={"planner": "mpc", "mpc": {"horizon": 2, "iterations": 2}}))
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "store"), "--workers", "1")
    assert code == 0, err
    by = {s["step"]: s for s in out["steps"]}
    st = Store(tmp_path / "store")
    rollouts = demos_io.read(st.find("demos", by["simulate round 2"]["id"]).path)
    assert set(rollouts.episodes["policy"]) == {by["teach active-teach"]["id"]}
    replanned = json.loads((st.find("policy", by["teach active-teach round 2"]["id"]).path / "policy.json").read_text())
    assert replanned["policy_type"] == "mpc" and replanned["model"] == by["fit round 2"]["id"]
