"""`midle report` over several evaluations: each evaluation's verdict, and the pooled one recomputed by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from report_data import publish_evaluation, table_evaluation
from scipy import stats

from midle_cli.reporting.pooling import stouffer

TEACH = {"active-teach": 1.0, "oracle": 0.9, "passive-learn": 3.0, "random": 3.0}
ASSIST = {"learning-assist": 1.0, "oracle": 0.9, "static-assist": 1.3, "random": 2.5}


def report(cli, store: Path, *ids: str) -> dict:
    args = [a for i in ids for a in ("--evaluation", i)]
    result = cli("report", "--store", str(store), "--format", "json", "--json", *args)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def hyp(stats_: dict, hid: str) -> dict:
    return next(h for h in stats_["hypotheses"] if h["id"] == hid)


def evaluation(store: Path, levels: dict, first_seed: int, noise: int, seeds: int = 5, **kw) -> tuple[str, pd.DataFrame]:
    """An evaluation whose seeds are first_seed..first_seed+seeds-1 (disjoint across pipeline seeds), and its steps."""
    steps, info = table_evaluation(levels, seeds=seeds, seed=noise, **kw)
    steps["seed"] += first_seed
    return publish_evaluation(store, steps, info, tag=f"{first_seed}-{noise}"), steps


def per_seed(steps: pd.DataFrame, baseline: str, column: str) -> np.ndarray:
    """Per-seed mean over episodes of a per-episode sum, computed from the steps alone."""
    rows = steps[steps["baseline"] == baseline]
    return rows.groupby(["seed", "episode"])[column].sum().groupby("seed").mean().sort_index().to_numpy()


def test_stouffer_is_the_closed_form() -> None:
    p = [0.02, 0.3, 0.004]
    z = sum(stats.norm.isf(v) for v in p) / np.sqrt(3)
    assert stouffer(p) == pytest.approx((z, stats.norm.sf(z)), rel=1e-12)
    # a test that points the other way (p near 1) pulls the combination down
    assert stouffer([0.001, 0.001, 0.999])[1] > stouffer([0.001, 0.001])[1]


def test_teaching_verdicts_per_evaluation_and_pooled(cli, store: Path) -> None:
    made = [evaluation(store, TEACH, 100 * k, noise=k) for k in range(3)]
    out = report(cli, store, *(aid for aid, _ in made))
    assert out["pooled"]["evaluations"] == [aid for aid, _ in made] and out["inputs"]["evaluation"] == made[0][0]
    h2 = hyp(out, "H2")
    ps = {}
    for other in ("passive-learn", "random"):
        ps[other] = [stats.ttest_ind(per_seed(s, "active-teach", "theta_error"), per_seed(s, other, "theta_error"), equal_var=False,
                                     alternative="less").pvalue for _, s in made]
        z = sum(stats.norm.isf(p) for p in ps[other]) / np.sqrt(3)
        test = next(t for t in h2["tests"] if t["name"] == f"active-teach < {other}")
        assert test["p_value"] == pytest.approx(stats.norm.sf(z), rel=1e-9) and test["statistic"] == pytest.approx(z, rel=1e-9)
        assert test["n"] == 3 and "Stouffer" in test["test"]
    every = pd.concat([s for _, s in made])
    ratio = per_seed(every, "active-teach", "theta_error").mean() / per_seed(every, "oracle", "theta_error").mean()
    check = next(c for c in h2["checks"] if c["name"].startswith("mean(active-teach) / mean(oracle)"))
    assert check["value"] == pytest.approx(ratio, rel=1e-9)
    oracle = per_seed(every, "oracle", "theta_error")  # the Oracle's own spread: over the 15 seeds of all three evaluations
    assert h2["oracle_spread"]["seeds"] == 15
    assert h2["oracle_spread"]["std_rel"] == pytest.approx(oracle.std(ddof=1) / oracle.mean(), rel=1e-9)
    assert h2["oracle_spread"]["p90_rel"] == pytest.approx(np.percentile(oracle, 90) / oracle.mean(), rel=1e-9)
    # each evaluation's own verdict and p are those of a report of that evaluation alone
    for (aid, _), each, p in zip(made, h2["per_evaluation"], ps["passive-learn"]):
        alone = hyp(report(cli, store, aid), "H2")
        assert each["evaluation"] == aid and each["verdict"] == alone["verdict"] == "supported"
        assert each["p_value"] == pytest.approx(p, rel=1e-9) == alone["p_value"]
    assert h2["verdict"] == "supported" and hyp(out, "H3")["verdict"] == "supported"
    assert out["evaluation"]["seeds"] == 15


def test_a_failing_seed_is_shown_and_weighs_on_the_pooled_test(cli, store: Path) -> None:
    good = [evaluation(store, TEACH, 100 * k, noise=k)[0] for k in range(2)]
    bad = evaluation(store, {**TEACH, "active-teach": 3.0}, 200, noise=7)[0]
    out = report(cli, store, *good, bad)
    each = {e["evaluation"]: e["verdict"] for e in hyp(out, "H2")["per_evaluation"]}
    assert each == {good[0]: "supported", good[1]: "supported", bad: "not supported"}
    both = hyp(report(cli, store, *good), "H2")["tests"][0]["p_value"]
    assert hyp(out, "H2")["tests"][0]["p_value"] > both


def test_assistance_pools_h4_and_h5(cli, store: Path) -> None:
    made = [evaluation(store, ASSIST, 50 * k, noise=k, task="goal-influence", cost={"learning-assist": 1.0, "static-assist": 1.2})
            for k in range(3)]
    out = report(cli, store, *(aid for aid, _ in made))
    for hid, column in (("H4", "theta_error"), ("H5", "task_cost")):
        ps = [stats.ttest_ind(per_seed(s, "learning-assist", column), per_seed(s, "static-assist", column), equal_var=False,
                              alternative="less").pvalue for _, s in made]
        z = sum(stats.norm.isf(p) for p in ps) / np.sqrt(3)
        h = hyp(out, hid)
        assert h["p_value"] == pytest.approx(stats.norm.sf(z), rel=1e-9)
        assert h["verdict"] == ("supported" if stats.norm.sf(z) < 0.01 else "not supported")
        assert [e["p_value"] for e in h["per_evaluation"]] == pytest.approx(ps, rel=1e-9)
    assert hyp(out, "H2")["verdict"] == "not testable" and "assistance" in hyp(out, "H2")["reason"]


def test_the_documents_list_each_evaluations_verdict(cli, store: Path) -> None:
    ids = [evaluation(store, TEACH, 100 * k, noise=k)[0] for k in range(2)]
    result = cli("report", "--store", str(store), "--format", "md", *(a for i in ids for a in ("--evaluation", i)))
    assert result.exit_code == 0, result.stderr
    assert "alone: 2/2 supported" in result.stdout
    folder = next((store / "report").glob("[0-9a-f]*"))
    text = (folder / "report.md").read_text()
    assert f"Each evaluation: {ids[0]} supported" in text and f"pooled ({ids[0]}, {ids[1]})" in text


def test_evaluations_sharing_seeds_are_refused(cli, store: Path) -> None:
    a = evaluation(store, TEACH, 0, noise=1)[0]
    b = evaluation(store, TEACH, 3, noise=2)[0]
    result = cli("report", "--store", str(store), "--evaluation", a, "--evaluation", b)
    assert result.exit_code == 3
    assert f"evaluations {a} and {b} both hold evaluation seed 3" in result.stderr and "midle evaluate --seed S" in result.stderr
    assert "Traceback" not in result.stderr and not (store / "report").exists()


def test_evaluations_of_different_tasks_are_refused(cli, store: Path) -> None:
    a = evaluation(store, TEACH, 0, noise=1)[0]
    b = evaluation(store, ASSIST, 100, noise=2, task="goal-influence")[0]
    result = cli("report", "--store", str(store), "--evaluation", a, "--evaluation", b)
    assert result.exit_code == 3 and f"evaluations {a} and {b} differ in task" in result.stderr


def test_evaluations_of_different_people_are_refused_and_a_report_says_who_was_evaluated(cli, store: Path) -> None:
    a = evaluation(store, TEACH, 0, noise=1)[0]  # info.json without people: made before evaluate.people, every person at theta_0
    steps, info = table_evaluation(TEACH, seeds=5, seed=2)
    steps["seed"] += 100
    b = publish_evaluation(store, steps, {**info, "people": "demos", "streams": "separate"}, tag="demos")
    result = cli("report", "--store", str(store), "--evaluation", a, "--evaluation", b)
    assert result.exit_code == 3 and f"evaluations {a} and {b} differ in evaluated people (prior against demos)" in result.stderr
    for eid, people, words in ((a, "prior", "every evaluated person at the task's theta_0"),
                               (b, "demos", "each evaluated person's theta_0 drawn with the demos' spread")):
        out = json.loads(cli("report", "--store", str(store), "--evaluation", eid, "--format", "md", "--json").stdout)
        assert out["evaluation"]["people"] == people and words in (store / "report" / out["id"] / "report.md").read_text()


def test_one_evaluation_named_twice_is_a_usage_error(cli, store: Path) -> None:
    a = evaluation(store, TEACH, 0, noise=1)[0]
    result = cli("report", "--store", str(store), "--evaluation", a, "--evaluation", a)
    assert result.exit_code == 2 and "names one evaluation twice" in result.stderr
