"""Study chains over several whole-pipeline seeds: disjoint evaluation seeds, and one pooled report of their evaluations."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
from pipeline_data import LANDER, midle
from studies import Chain, tiny, write_study

from midle_cli import pipeline
from midle_cli.errors import UsageError
from midle_cli.pipeline.steps import flags

# two whole-pipeline seeds of the miniature lunar lander, one pooled report of their evaluations
POOLED = Chain("lander", ("simulate", "fit", "teach", "evaluate"), task=LANDER, seed=[0, 1], pool=True,
               baselines=["active-teach"], settings=tiny())


def study(tmp_path: Path, chain: Chain = POOLED) -> Path:
    return write_study(tmp_path, [chain], name="pooled")


def test_a_pooled_chain_names_its_seeds_and_its_pooled_report(tmp_path: Path) -> None:
    s = pipeline.load(study(tmp_path))
    assert [c.name for c in s.chains] == ["lander/0", "lander/1"] and {c.pool for c in s.chains} == {"lander"}
    assert list(s.pools) == ["lander"] and [c.seed for c in s.pools["lander"]] == [0, 1]
    assert pipeline.load(study(tmp_path, dataclasses.replace(POOLED, pool=False))).pools == {}


def test_chain_seeds_evaluate_disjoint_seeds_unless_the_table_sets_one(tmp_path: Path) -> None:
    first, second = pipeline.load(study(tmp_path)).chains
    assert flags(first, "evaluate")["evaluate.seed"] == 0 and flags(second, "evaluate")["evaluate.seed"] == 2
    second = pipeline.load(study(tmp_path, POOLED.set(evaluate={"seed": 7}))).chains[1]
    assert flags(second, "evaluate")["evaluate.seed"] == 7


@pytest.mark.parametrize(("change", "message"), [
    ({"extra": {"pool": 1}}, "pool must be true or false, got 1"),
    ({"seed": 3}, r"pool = true needs several seeds \(e.g. seed = \[0, 1, 2\]\), got seed = 3"),
    ({"stages": ("simulate", "fit", "teach")},
     "pool = true pools the chain's evaluations, but its stages have no evaluate"),
])
def test_a_bad_pool_is_a_usage_error_naming_the_chain(tmp_path: Path, change: dict[str, Any], message: str) -> None:
    with pytest.raises(UsageError, match=rf"study file .*, chain lander: {message}"):
        pipeline.load(study(tmp_path, dataclasses.replace(POOLED, **change)))


@pytest.mark.slow  # a whole study or a process of its own: seconds each, `make test-slow`
def test_the_pipeline_pools_the_seeds_evaluations_in_one_report(tmp_path: Path) -> None:
    path, store = study(tmp_path), tmp_path / "store"
    code, out, err = midle("pipeline", "--config", str(path), "--store", str(store))
    assert code == 0, err
    by = {(s["chain"], s["step"]): s for s in out["steps"]}
    assert out["steps"][-1]["step"] == "report (pooled)" and out["steps"][-1]["chain"] == "lander"
    evaluations = [by[(f"lander/{k}", "evaluate")]["id"] for k in (0, 1)]
    stats = json.loads(Path(out["reports"]["lander"]).read_text())
    assert stats["pooled"]["evaluations"] == evaluations and stats["evaluation"]["seeds"] == 4
    assert [e["evaluation"] for e in next(h for h in stats["hypotheses"] if h["id"] == "H2")["per_evaluation"]] == evaluations
    code, plan, _ = midle("pipeline", "--config", str(path), "--store", str(store), "--dry-run")
    assert code == 0 and plan["up_to_date"] and plan["steps"][-1]["id"] == out["steps"][-1]["id"]


# a teacher chain, then a simulated user study whose robot is that teacher's Active Teach policy
TEACHER = Chain("teacher", ("simulate", "fit", "teach"), task=LANDER, baselines=["active-teach"],
                settings=tiny("simulate", "fit", "teach"))
USER_STUDY = Chain("study", ("simulate", "report"), task=LANDER, policies_from=["teacher"], settings={
    "simulate": {"conditions": ["active-teaching", "no-teaching"], "participants": 3, "trials": 1}, **tiny("report")})


def test_a_simulated_user_study_runs_the_active_teach_policy_of_an_earlier_chain(tmp_path: Path) -> None:
    path, store = write_study(tmp_path, [TEACHER, USER_STUDY]), tmp_path / "store"
    code, out, err = midle("pipeline", "--config", str(path), "--store", str(store))
    assert code == 0, err
    by = {(s["chain"], s["step"]): s for s in out["steps"]}
    demos = by[("study", "simulate")]["id"]
    manifest = json.loads((store / "demos" / demos / "manifest.json").read_text())
    assert [i["id"] for i in manifest["inputs"]] == [by[("teacher", "teach active-teach")]["id"]]
    stats = json.loads(Path(out["reports"]["study"]).read_text())
    assert stats["user_study"]["status"] == "analysed" and stats["inputs"]["demos"] == demos
    code, plan, _ = midle("pipeline", "--config", str(path), "--store", str(store), "--dry-run")
    assert code == 0 and plan["up_to_date"]


def test_policies_from_must_name_an_earlier_chain_that_teaches(tmp_path: Path) -> None:
    path = write_study(tmp_path, [USER_STUDY, TEACHER])
    with pytest.raises(UsageError, match=r"chain study: policies_from names 'teacher', which is not an earlier chain that teaches "
                                         r"active-teach \(earlier chains: none\)"):
        pipeline.load(path)
