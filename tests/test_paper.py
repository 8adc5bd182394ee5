"""The paper's claims table: rows read from reports' stats.json, and a study's `paper` artifact made by the pipeline."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pipeline_data import copy_store, midle, small_chain
from studies import Chain, write_study

from midle_cli import pipeline
from midle_cli.artifacts import Store, paper_io
from midle_cli.errors import UsageError
from midle_cli.pipeline.steps import setting
from midle_cli.reporting.paper import Part, claims, expected, table
from midle_cli.stages import paper


def hypotheses(**verdicts: str) -> list[dict]:
    return [{"id": f"H{i}", "verdict": verdicts.get(f"H{i}", "not testable"), "p_value": 0.001 * i, "reason": f"reason {i}",
             "tests": []} for i in range(1, 8)]


def summary(**aucs: float) -> list[dict]:
    metric = lambda v: {"mean": v, "std": 0.1}  # noqa: E731
    return [{"baseline": b, "metrics": {"theta_error_auc": metric(v), "effort_first_quarter": metric(2.0), "effort_last_quarter": metric(0.5),
                                        "task_cost_total": metric(v * 10)}} for b, v in aucs.items()]


TEACHING = {"task": "robot-arm", "family": "teaching", "learner": "threshold",
            "summary": summary(**{"active-teach": 2.0, "oracle": 1.5, "passive-learn": 4.0, "random": 3.5})}
FIT = {"val_loglik_epoch0": -1.0, "val_loglik_best": 4.0, "theta_error_epoch0": 0.1, "theta_error_best": 0.02,
       "theta_error_reference_best": 0.08}


def test_rows_carry_the_reports_verdicts_numbers_and_the_papers_expectation() -> None:
    stats = {"fit": FIT, "evaluation": TEACHING, "user_study": None, "hypotheses": hypotheses(H1="supported", H2="supported", H3="supported")}
    rows = claims([Part("fig3/arm", "robot-arm, threshold", "r1", stats)])
    assert [r["claim"] for r in rows] == ["H1", "H2", "H3", "H7"]
    h1, h2, h3, h7 = rows
    assert h1["numbers"].startswith("val log-lik/step -1 → 4, theta error 0.1 → 0.02 (theta^_0 held: 0.08); p = 0.001")
    assert "active-teach 2, oracle 1.5, passive-learn 4, random 3.5" in h2["numbers"] and h2["agrees"] is True
    # the paper reports H3 failing for the threshold learner on the arm: a supported H3 there disagrees
    assert expected("H3", stats) == "not supported" and h3["agrees"] is False and "last / first quarter 0.25" in h3["numbers"]
    assert h7["verdict"] == "not testable" and h7["agrees"] is None and h7["paper_verdict"] == "not supported"
    assert table(rows)[2].startswith("| H1 | Figure 2 | robot-arm, threshold | supported |") and table(rows)[4].endswith("| **no** |")


def test_a_pooled_report_says_how_many_seeds_support_it_alone() -> None:
    h = hypotheses(H4="supported", H5="not supported")
    h[3]["per_evaluation"] = [{"verdict": "supported"}, {"verdict": "not supported"}, {"verdict": "supported"}]
    stats = {"fit": None, "user_study": None, "hypotheses": h, "evaluation": {
        "task": "goal-influence", "family": "assistance", "learner": "bayes",
        "summary": summary(**{"learning-assist": 1.0, "static-assist": 2.0, "oracle": 0.9, "random": 3.0})}}
    rows = claims([Part("fig4/goal", "goal-influence, bayes", "r2", stats)])
    assert [(r["claim"], r["verdict"], r["agrees"]) for r in rows] == [
        ("H4", "supported (alone: 2 of 3 seeds)", True), ("H5", "not supported", False), ("H7", "not testable", None)]
    assert rows[1]["numbers"] == "task cost learning-assist 10 vs static-assist 20; p = 0.005"


def test_settings_say_where_each_learning_rule_comes_from(tmp_path: Path) -> None:
    chain = Chain("c", ("simulate", "fit"), task="robot-arm", learner=["likelihood", "threshold", "prediction-error"])
    path = write_study(tmp_path, [chain], file="s.toml")
    labels = [setting(c) for c in pipeline.load(path).chains]
    assert labels == ["robot-arm, likelihood: the paper's rule, theta + eta grad P(u | x; theta)",
                      "robot-arm, threshold: the paper's threshold variant of the prediction-error rule (the authors' later code)",
                      "robot-arm, prediction-error: the authors' later code"]


def test_settings_name_a_model_predictive_robot_and_its_horizon(tmp_path: Path) -> None:
    chain = Chain("c", ("simulate", "fit", "teach"), task="preference-influence",
                  settings={"teach": {"planner": "mpc"}})
    path = write_study(tmp_path, [chain], file="s.toml")
    assert setting(pipeline.load(path).chains[0]).endswith("; model-predictive robots, 10-step plans")
    path = write_study(tmp_path, [chain.set(teach={"mpc": {"horizon": 40}})], file="s.toml")
    assert setting(pipeline.load(path).chains[0]) == ("preference-influence, likelihood: the paper's rule, theta + eta grad P(u | x; theta); "
                                                      "model-predictive robots, 40-step plans")


def test_a_study_with_paper_ends_in_one_paper_artifact(study_store, tmp_path: Path) -> None:
    _, source, first = study_store
    store = copy_store(source, tmp_path / "store")  # the shared study's store, run already: only the paper step is new
    study = write_study(tmp_path, [small_chain()], name="small", paper=True)
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(store))
    assert code == 0, err
    assert [s["status"] for s in out["steps"]] == ["up to date"] * len(first["steps"]) + ["ran"]
    last = out["steps"][-1]
    assert (last["step"], last["kind"], last["chain"]) == ("paper", "paper", "small") and out["paper"] == last["path"]
    made = json.loads((Path(last["path"]).parent / paper_io.CLAIMS).read_text())
    report_id = next(s["id"] for s in out["steps"] if s["step"] == "report")
    stats = json.loads((store / "report" / report_id / "stats.json").read_text())
    verdicts = {h["id"]: h["verdict"] for h in stats["hypotheses"]}
    assert [r["claim"] for r in made["claims"]] == ["H1", "H2", "H3", "H7"]
    assert all(r["verdict"] == verdicts[r["claim"]] and r["report"] == report_id for r in made["claims"][:3])
    assert [i["role"] for i in Store(store).find("paper", made["id"]).manifest["inputs"]] == ["lander"]
    code, again, _ = midle("pipeline", "--config", str(study), "--store", str(store))
    assert code == 0 and again["up_to_date"] and again["paper"] == out["paper"]
    code, checked, err = midle("verify", made["id"], "--store", str(store))
    assert code == 0, err


def test_the_paper_shows_the_claims_first_and_each_reports_figures(study_store, tmp_path: Path) -> None:
    _, source, first = study_store
    store = copy_store(source, tmp_path / "store")
    evaluation = next(s["id"] for s in first["steps"] if s["step"] == "evaluate")
    code, out, err = midle("report", "--evaluation", evaluation, "--format", "md", "--store", str(store))
    assert code == 0, err
    result = paper.run("small", Store(store), [paper.Source("lander", "lunar-lander, prediction-error", out["id"])])
    folder = result.artifact.path
    text = (folder / "paper.md").read_text()
    assert text.startswith("# The paper's claims: study small\n\n| claim |") and "## lander: lunar-lander, prediction-error" in text
    names = sorted(f"0-{Path(f['file']).name}" for f in out["figures"])
    assert names and sorted(p.name for p in (folder / "figures").iterdir()) == names
    assert all(f"](figures/{n})" in text for n in names)
    assert paper.run("small", Store(store), [paper.Source("lander", "lunar-lander, prediction-error", out["id"])]).up_to_date


def test_paper_must_be_true_or_false(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"  # raw text: a study the loader must refuse, as a user would write it
    path.write_text('[study]\npaper = "yes"\n[[chain]]\nname = "c"\nstages = ["simulate"]\ntask = "robot-arm"\n')
    with pytest.raises(UsageError, match=r"\[study\] paper must be true or false, got 'yes'"):
        pipeline.load(path)
