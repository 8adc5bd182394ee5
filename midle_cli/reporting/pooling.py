"""H2-H5 over several evaluations (one per whole-pipeline seed): each evaluation's verdict, and a pooled verdict.

Each evaluation comes from its own demos, fit and policies, so a verdict that holds for one fit
may not hold for another. The pooled verdict keeps every criterion of the single-evaluation
hypothesis and decides it once over all evaluations:

- a p-value criterion becomes Stouffer's combination of the evaluations' one-sided p-values
  (``scipy.stats.combine_pvalues(method='stouffer')``: z = sum_i Phi^-1(1 - p_i) / sqrt(k), equal
  weights, since every evaluation has the same number of seeds): valid because evaluations with
  disjoint seeds are independent (the pipeline gives chain seed s the evaluation seeds from
  s x seeds); evaluations that share a seed are refused;
- a ratio criterion (Active Teach / Oracle, effort last / first quarter) is computed on the
  seeds of all evaluations together, i.e. the ratio of the pooled means;
- the effect shown is the difference of the pooled means with the Welch (or paired) interval
  over all seeds, labelled as such.

Every evaluation's own verdict and first p-value are kept beside the pooled verdict.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from midle_cli.errors import InvalidInputError
from midle_cli.reporting.statistics import ALPHA, Check, Hypothesis, TestResult, number
from midle_cli.reporting.tables import EvaluationTables

RULE = ("each evaluation's hypothesis tested on its own seeds; pooled: every p-value criterion by Stouffer's combination of the "
        "evaluations' one-sided p-values (scipy.stats.combine_pvalues, method='stouffer', equal weights), every ratio criterion on "
        "the seeds of all evaluations together")
STOUFFER = "Stouffer's combination of the evaluations' one-sided p-values (scipy.stats.combine_pvalues, method='stouffer')"


def check_poolable(evs: list[EvaluationTables]) -> None:
    """An InvalidInputError unless the evaluations share task, learner and baselines and have disjoint seeds."""
    first = evs[0]
    for ev in evs[1:]:
        for what, get in (("task", _task), ("learner", _learner), ("baselines", lambda e: e.present), ("evaluated people", _people)):
            if get(ev) != get(first):
                raise InvalidInputError(f"evaluations {first.id} and {ev.id} differ in {what} ({get(first)} against {get(ev)}): they "
                                        "cannot be pooled; fix: pass --evaluation once per pipeline seed of one task and learner")
    seen: dict[int, str] = {}
    for ev in evs:
        for seed in sorted(int(s) for s in ev.episodes["seed"].unique()):
            if seed in seen:
                raise InvalidInputError(f"evaluations {seen[seed]} and {ev.id} both hold evaluation seed {seed}: their untrained baselines "
                                        "ran the same draws, so their tests are not independent and cannot be combined; fix: evaluate "
                                        "each with its own seeds (midle evaluate --seed S; a study chain of seed s starts at s x seeds)")
            seen[seed] = ev.id


def _task(ev: EvaluationTables) -> Any:
    return ev.info.get("task")


def _learner(ev: EvaluationTables) -> Any:
    return ev.info.get("learner")


def _people(ev: EvaluationTables) -> Any:
    return ev.info.get("people", "prior")  # evaluations made before evaluate.people started every person at theta_0


def concat(evs: list[EvaluationTables]) -> EvaluationTables:
    """The evaluations as one table of all their seeds (seeds are disjoint, see check_poolable); info from the first."""
    ids = ", ".join(ev.id for ev in evs)
    return EvaluationTables(f"pooled ({ids})", pd.concat([ev.steps for ev in evs], ignore_index=True),
                            pd.concat([ev.episodes for ev in evs], ignore_index=True), dict(evs[0].info))


def stouffer(p_values: list[float]) -> tuple[float, float]:
    """(z, p) of Stouffer's combination of one-sided p-values with equal weights."""
    z, p = stats.combine_pvalues(np.asarray(p_values, dtype=np.float64), method="stouffer")
    return float(z), float(p)


def _combined(name: str, whole: TestResult | None, tests: list[TestResult | None], ids: list[str]) -> TestResult:
    """One test combined over evaluations; its means and effect are the pooled ones (``whole``)."""
    base = whole or TestResult(name, STOUFFER, "less", "", "", 0, 0, 0)
    out = TestResult(name, STOUFFER, "less", base.a, base.b, base.n_a, base.n_b, len(tests), base.mean_a, base.mean_b,
                     effect=base.effect)
    if out.effect is not None:
        out.effect.description += f", over the seeds of all {len(tests)} evaluations"
    missing = [i for i, t in zip(ids, tests) if t is None or t.p_value is None]
    if missing:
        out.reason = f"{name} has no p-value in evaluation(s) {', '.join(missing)}: nothing to combine"
        return out
    z, p = stouffer([t.p_value for t in tests if t is not None and t.p_value is not None])
    out.statistic, out.p_value = number(z), number(p)
    return out


def pooled(test: Callable[[EvaluationTables | None], Hypothesis], evs: list[EvaluationTables]) -> Hypothesis:
    """A hypothesis (h2..h5 of hypotheses) decided over several evaluations, with each evaluation's verdict kept."""
    per = [test(ev) for ev in evs]
    whole = test(concat(evs))
    ids = [ev.id for ev in evs]
    h = Hypothesis(whole.id, whole.claim, f"evaluations {', '.join(ids)} (pooled)", f"{whole.operationalisation}; over "
                   f"{len(evs)} evaluations: {RULE}")
    h.per_evaluation = [_verdict(ev.id, p) for ev, p in zip(evs, per)]
    h.oracle_spread = whole.oracle_spread  # over every seed of every evaluation: each pipeline seed's own Oracle policy included
    if not whole.checks:  # the hypothesis does not apply (wrong family, missing baseline): say why, as for one evaluation
        return h.decide(whole.reason or "nothing to test")
    by_name = [{t.name: t for t in p.tests} for p in per]
    h.tests = [_combined(t.name, t, [b.get(t.name) for b in by_name], ids) for t in whole.tests]
    combined = {f"p({t.name})": t for t in h.tests}
    h.checks = [Check(f"{c.name}, combined over {len(evs)} evaluations", combined[c.name].p_value, "<", ALPHA)
                if c.name in combined else c for c in whole.checks]
    return h.decide()


def _verdict(aid: str, h: Hypothesis) -> dict[str, Any]:
    first = h.tests[0].p_value if h.tests else None
    return {"evaluation": aid, "verdict": h.verdict, "p_value": first, "reason": h.reason}
