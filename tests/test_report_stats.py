"""`midle report` statistics: an independent recomputation from steps.parquet, verdicts that flip with the data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from report_data import episode_table, publish_evaluation, quarter, rollout_evaluation, table_evaluation
from scipy import stats

from midle_cli.reporting.statistics import Check, Hypothesis, paired_less, welch_less

TOL = {"rel": 1e-9, "abs": 1e-12}


def report_stats(cli, store: Path, *args: str) -> dict:
    result = cli("report", "--store", str(store), "--format", "json", "--json", *args)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def hyp(stats_: dict, hid: str) -> dict:
    return next(h for h in stats_["hypotheses"] if h["id"] == hid)


@pytest.fixture(scope="module")
def lander(tmp_path_factory) -> tuple[Path, str]:
    """A realistic lunar-lander evaluation: every teaching baseline rolled out against the true learner."""
    store = tmp_path_factory.mktemp("lander") / "store"
    steps, info = rollout_evaluation("lunar-lander", seeds=5, episodes=3)
    return store, publish_evaluation(store, steps, info)


def per_seed_from_steps(folder: Path) -> pd.DataFrame:
    """Independent of the report: per (baseline, seed) means of episode summaries computed from steps.parquet."""
    steps = pq.read_table(folder / "steps.parquet").to_pandas().sort_values(["baseline", "seed", "episode", "t"])
    rows = []
    for (b, s, _e), g in steps.groupby(["baseline", "seed", "episode"]):
        q = quarter(len(g))
        rows.append({"baseline": b, "seed": s, "auc": g["theta_error"].sum(), "first": g["effort"].iloc[:q].mean(),
                     "last": g["effort"].iloc[-q:].mean(), "cost": g["task_cost"].sum()})
    return pd.DataFrame(rows).groupby(["baseline", "seed"]).mean()


def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float, float, float]:
    one = stats.ttest_ind(a, b, equal_var=False, alternative="less")
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    return one.statistic, one.pvalue, a.mean() - b.mean(), ci.low, ci.high


def assert_test(test: dict, expected: tuple[float, ...]) -> None:
    statistic, p, effect, low, high = expected
    assert test["statistic"] == pytest.approx(statistic, **TOL) and test["p_value"] == pytest.approx(p, **TOL)
    e = test["effect"]
    assert e["estimate"] == pytest.approx(effect, **TOL)
    assert e["ci_low"] == pytest.approx(low, **TOL) and e["ci_high"] == pytest.approx(high, **TOL)


def test_h2_h3_agree_with_a_recomputation_from_steps_parquet(cli, lander) -> None:
    store, eid = lander
    out = report_stats(cli, store, "--evaluation", eid)
    seeds = per_seed_from_steps(store / "evaluation" / eid)
    auc = {b: seeds.loc[b, "auc"].to_numpy() for b in ("active-teach", "oracle", "passive-learn", "random")}
    h2 = hyp(out, "H2")
    for test, other in zip(h2["tests"], ("passive-learn", "random")):
        assert test["name"] == f"active-teach < {other}" and test["n_a"] == 5 and test["n_b"] == 5
        assert_test(test, welch(auc["active-teach"], auc[other]))
        assert test["mean_a"] == pytest.approx(auc["active-teach"].mean(), **TOL)
    ratio = next(c for c in h2["checks"] if "oracle" in c["name"])
    assert ratio["value"] == pytest.approx(auc["active-teach"].mean() / auc["oracle"].mean(), **TOL)
    p_ok = all(t["p_value"] < 0.01 for t in h2["tests"])
    assert h2["verdict"] == ("supported" if p_ok and ratio["value"] <= 1.5 else "not supported")
    h3 = hyp(out, "H3")
    first, last = seeds.loc["active-teach", "first"].to_numpy(), seeds.loc["active-teach", "last"].to_numpy()
    one, ci = stats.ttest_rel(last, first, alternative="less"), stats.ttest_rel(last, first).confidence_interval(0.95)
    assert_test(h3["tests"][0], (one.statistic, one.pvalue, (last - first).mean(), ci.low, ci.high))
    effort_ratio = next(c for c in h3["checks"] if "quarter" in c["name"])["value"]
    assert effort_ratio == pytest.approx(last.mean() / first.mean(), **TOL)
    assert h3["verdict"] == ("supported" if effort_ratio < 0.3 and one.pvalue < 0.01 else "not supported")
    assert {hyp(out, h)["verdict"] for h in ("H4", "H5")} == {"not testable"} and "teaching task" in hyp(out, "H4")["reason"]
    summary = {row["baseline"]: row for row in out["evaluation"]["summary"]}
    assert summary["oracle"]["metrics"]["theta_error_auc"]["mean"] == pytest.approx(auc["oracle"].mean(), **TOL)
    assert summary["oracle"]["metrics"]["theta_error_auc"]["std"] == pytest.approx(auc["oracle"].std(ddof=1), **TOL)


def test_h4_h5_agree_with_a_recomputation_and_flip_with_the_data(cli, store: Path) -> None:
    levels = {"learning-assist": 1.0, "oracle": 0.9, "static-assist": 2.0, "random": 2.5}
    steps, info = table_evaluation(levels, seeds=6, cost={"learning-assist": 1.0, "static-assist": 1.6}, task="goal-influence")
    eid = publish_evaluation(store, steps, info, tag="assist")
    out = report_stats(cli, store, "--evaluation", eid)
    seeds = per_seed_from_steps(store / "evaluation" / eid)
    for hid, column in (("H4", "auc"), ("H5", "cost")):
        a, b = seeds.loc["learning-assist", column].to_numpy(), seeds.loc["static-assist", column].to_numpy()
        assert_test(hyp(out, hid)["tests"][0], welch(a, b))
        assert hyp(out, hid)["verdict"] == "supported"
    assert hyp(out, "H2")["verdict"] == "not testable" and "assistance task" in hyp(out, "H2")["reason"]
    # the same evaluation with Static Assist as good as Learning Assist: both verdicts flip
    steps, info = table_evaluation({**levels, "static-assist": 1.0}, seeds=6, cost={"learning-assist": 1.0, "static-assist": 1.0},
                                   task="goal-influence")
    out = report_stats(cli, store, "--evaluation", publish_evaluation(store, steps, info, tag="assist-null"))
    assert [hyp(out, h)["verdict"] for h in ("H4", "H5")] == ["not supported", "not supported"]
    assert hyp(out, "H4")["reason"].startswith("failed: p(learning-assist < static-assist)")


@pytest.mark.parametrize(("levels", "decay", "h2", "h3"), [
    ({"active-teach": 1.0, "oracle": 0.9, "passive-learn": 3.0, "random": 3.0}, True, "supported", "supported"),
    ({"active-teach": 3.0, "oracle": 0.9, "passive-learn": 3.0, "random": 3.0}, True, "not supported", "supported"),
    ({"active-teach": 1.0, "oracle": 0.5, "passive-learn": 3.0, "random": 3.0}, False, "not supported", "not supported"),
])
def test_teaching_verdicts_follow_the_data(cli, store: Path, levels: dict, decay: bool, h2: str, h3: str) -> None:
    steps, info = table_evaluation(levels, seeds=6, effort_decay={"active-teach": decay})
    out = report_stats(cli, store, "--evaluation", publish_evaluation(store, steps, info))
    assert hyp(out, "H2")["verdict"] == h2 and hyp(out, "H3")["verdict"] == h3
    if levels["oracle"] == 0.5:  # tests pass, the oracle ratio (2.0) does not: not supported, and it says why
        assert "mean(active-teach) / mean(oracle)" in hyp(out, "H2")["reason"] and "needs <= 1.5" in hyp(out, "H2")["reason"]


def oracle_spread_by_hand(auc: np.ndarray) -> dict:
    """The Oracle's per-seed AUC relative to its mean, computed here: std (ddof 1), 10th / 90th percentiles, standard error."""
    m = auc.mean()
    return {"seeds": len(auc), "mean": m, "std_rel": auc.std(ddof=1) / m, "p10_rel": np.percentile(auc, 10) / m,
            "p90_rel": np.percentile(auc, 90) / m, "sem_rel": auc.std(ddof=1) / m / np.sqrt(len(auc))}


@pytest.mark.parametrize("spread", [0.05, 0.3])
def test_the_oracles_own_spread_stands_beside_the_ratio_to_it(cli, store: Path, spread: float) -> None:
    levels = {"active-teach": 1.1, "oracle": 1.0, "passive-learn": 3.0, "random": 3.0}
    steps, info = table_evaluation(levels, seeds=10, spread=spread, seed=3)
    eid = publish_evaluation(store, steps, info, tag=f"spread-{spread}")
    out = report_stats(cli, store, "--evaluation", eid)
    auc = per_seed_from_steps(store / "evaluation" / eid).loc["oracle", "auc"].to_numpy()
    h2 = hyp(out, "H2")
    assert h2["oracle_spread"] == pytest.approx(oracle_spread_by_hand(auc), **TOL)
    assert h2["oracle_spread"]["std_rel"] == pytest.approx(spread, rel=0.5)  # table_evaluation draws each seed's level with it
    assert all("oracle_spread" not in hyp(out, h) for h in ("H1", "H3", "H4", "H5"))
    sp = h2["oracle_spread"]
    words = (f"std {sp['std_rel']:.1%} of its mean across its 10 seeds, 10-90 % of seeds at {sp['p10_rel']:.2f}-{sp['p90_rel']:.2f}x "
             f"its mean, standard error of its mean {sp['sem_rel']:.1%}")
    written = cli("report", "--store", str(store), "--evaluation", eid, "--format", "md", "--json")
    markdown = (store / "report" / json.loads(written.stdout)["id"] / "report.md").read_text()
    shown = cli("report", "--store", str(store), "--evaluation", eid, "--format", "md")  # up to date: the terminal's table
    assert shown.exit_code == 0, shown.stderr
    item = next(line for line in markdown.splitlines() if line.startswith("- **H2**"))
    ratio = next(c for c in h2["checks"] if "oracle" in c["name"])["value"]
    assert f"mean(active-teach) / mean(oracle) of theta_error_auc = {ratio:.4g}" in item and words in item
    assert "the Oracle's own " + words in " ".join(shown.stdout.split())  # the terminal's caption under the verdicts


def test_a_single_seed_is_not_testable_instead_of_nan(cli, store: Path) -> None:
    steps, info = table_evaluation({"active-teach": 1.0, "oracle": 0.9, "passive-learn": 3.0, "random": 3.0}, seeds=1)
    eid = publish_evaluation(store, steps, info)
    out = report_stats(cli, store, "--evaluation", eid)
    for hid in ("H2", "H3"):
        h = hyp(out, hid)
        assert h["verdict"] == "not testable" and h["p_value"] is None and "a test needs at least 2" in h["reason"]
        assert all(t["computable"] is False for t in h["tests"])
    assert any("one seed only" in n for n in out["notes"])
    assert "oracle_spread" not in hyp(out, "H2")  # one seed has no spread
    text = (store / "report" / out["id"] / "stats.json").read_text()
    assert "NaN" not in text and "Infinity" not in text


def test_a_missing_baseline_is_named_and_the_rest_is_reported(cli, store: Path) -> None:
    steps, info = table_evaluation({"active-teach": 1.0, "passive-learn": 3.0, "random": 3.0}, seeds=5)
    eid = publish_evaluation(store, steps, info)
    result = cli("report", "--store", str(store), "--evaluation", eid, "--format", "md", "--json")
    assert result.exit_code == 0, result.stderr
    out = json.loads(result.stdout)
    h2 = hyp(out, "H2")
    assert h2["verdict"] == "not testable" and "no oracle baseline" in h2["reason"]
    assert [t["computable"] for t in h2["tests"]] == [True, True]  # the comparisons that can be made still are
    assert out["evaluation"]["missing_baselines"] == ["oracle"] and out["evaluation"]["baselines"] == ["active-teach", "passive-learn", "random"]
    assert hyp(out, "H3")["verdict"] == "supported"
    md = (store / "report" / out["id"] / "report.md").read_text()
    assert "Missing baselines: oracle" in md and "figures/teaching.png" in md


def test_welch_and_paired_tests_say_why_they_cannot_run() -> None:
    same = welch_less(np.ones(4), np.ones(4), name="a < b", a_label="a", b_label="b", metric="m")
    assert same.p_value is None and "does not vary" in (same.reason or "")
    short = paired_less(np.ones(1), np.zeros(1), name="a < b", a_label="a", b_label="b", metric="m", unit="episodes")
    assert short.p_value is None and short.reason == "a has 1 episodes; a test needs at least 2"
    nan = welch_less(np.array([1.0, np.nan]), np.ones(3), name="a < b", a_label="a", b_label="b", metric="m")
    assert nan.p_value is None and "non-finite" in (nan.reason or "")
    h = Hypothesis("H9", "claim", "src", "op", tests=[same], checks=[Check("p(a < b)", None, "<", 0.01)]).decide()
    assert h.verdict == "not testable" and "does not vary" in h.reason
    h = Hypothesis("H9", "claim", "src", "op", checks=[Check("x", 0.2, "<", 0.3), Check("y", 0.02, "<", 0.01)]).decide()
    assert h.verdict == "not supported" and h.reason == "failed: y = 0.02 (needs < 0.01)"


@pytest.mark.slow
def test_the_pipelines_own_evaluation_agrees_with_a_recomputation(cli, store: Path) -> None:
    """simulate -> fit -> teach (active-teach, oracle) -> evaluate -> report, checked against steps.parquet to 1e-9."""
    s = ("--store", str(store))
    for args in (("simulate", "--episodes", "10", "--steps", "8"), ("fit", "--epochs", "2")):
        assert cli(*args, *s).exit_code == 0
    for baseline in ("active-teach", "oracle"):
        assert cli("teach", "--baseline", baseline, "--timesteps", "512", "--n-envs", "8", "--set", "teach.n_steps=32",
                   "--set", "teach.batch_size=64", *s).exit_code == 0
    assert cli("evaluate", "--seeds", "4", "--episodes", "2", "--workers", "1", *s).exit_code == 0
    eid = Path(store / "evaluation" / "latest").read_text().strip()
    out = report_stats(cli, store)
    assert out["inputs"]["evaluation"] == eid
    assert not [n for n in out["notes"] if "disagrees with steps.parquet" in n]  # episodes.parquet agrees with steps.parquet
    seeds = per_seed_from_steps(store / "evaluation" / eid)
    auc = {b: seeds.loc[b, "auc"].to_numpy() for b in ("active-teach", "oracle", "passive-learn", "random")}
    for test, other in zip(hyp(out, "H2")["tests"], ("passive-learn", "random")):
        assert_test(test, welch(auc["active-teach"], auc[other]))
    first, last = seeds.loc["active-teach", "first"].to_numpy(), seeds.loc["active-teach", "last"].to_numpy()
    one, ci = stats.ttest_rel(last, first, alternative="less"), stats.ttest_rel(last, first).confidence_interval(0.95)
    assert_test(hyp(out, "H3")["tests"][0], (one.statistic, one.pvalue, (last - first).mean(), ci.low, ci.high))


def test_episodes_that_disagree_with_their_steps_are_noted(cli, store: Path) -> None:
    steps, info = table_evaluation({"active-teach": 1.0, "oracle": 1.0, "passive-learn": 2.0, "random": 2.0}, seeds=3)
    episodes = episode_table(steps)
    episodes.loc[0, "theta_error_auc"] += 1.0
    out = report_stats(cli, store, "--evaluation", publish_evaluation(store, steps, info, episodes=episodes))
    assert out["notes"] == [f"episodes.parquet theta_error_auc disagrees with steps.parquet for 1 of {len(episodes)} episodes "
                            "(largest difference 1); the statistics use episodes.parquet"]


def _fit_tables(response: dict | None):
    from midle_cli.reporting.tables import FitTables

    curve = pd.DataFrame({"epoch": [0, 1], "train_loglik": [0.0, 1.0], "val_loglik": [0.0, 1.0], "theta_error": [0.3, 0.1],
                          "theta_error_reference": [0.3, 0.3]})
    rng = np.random.default_rng(0)
    err = rng.uniform(0.05, 0.1, 12)
    validation = pd.DataFrame({"episode_index": range(12), "participant": ["p"] * 12, "loglik_per_step": [1.0] * 12,
                               "theta_error": err, "theta_error_reference": err + 0.2})
    return FitTables("m", "lunar-lander", curve, validation, 1, response)


def test_h1_needs_the_response_to_the_robot_when_the_model_has_one() -> None:
    from midle_cli.reporting.hypotheses import h1

    assert h1(_fit_tables(None)).verdict == "supported"
    good = {"robot": "switching", "demos_robot": "structured", "episodes": 50, "slope": {"B_omega": 0.9}, "correlation": {"B_omega": 0.85}}
    assert h1(_fit_tables(good)).verdict == "supported"
    weak = {**good, "slope": {"B_omega": 0.68}}
    h = h1(_fit_tables(weak))
    assert h.verdict == "not supported" and "response slope(B_omega), held-out switching robot = 0.68 (needs >= 0.8)" in h.reason
