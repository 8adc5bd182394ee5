"""The paper's hypotheses H1-H5 (and H7) operationalised on a model and an evaluation.

Unit of analysis for H2-H5: the evaluation seed. Each seed's value is the mean over its episodes
of an episodes.parquet column, so episodes of one seed are not counted as independent.

- H1 (f_phi recovers theta_t): on the model's validation episodes, the paired one-sided t-test
  that the model's per-episode theta error is below the reference predictor's (theta^_0 held for
  every step); and, on the curve, the validation log-likelihood at the best epoch above epoch 0's
  and the theta error at the best epoch below epoch 0's.
- H2 (Active Teach aligns theta better than Passive Learn and Random, close to Oracle): Welch
  one-sided t-tests of theta_error_auc, active-teach < passive-learn and active-teach < random,
  and mean(active-teach) / mean(oracle) <= ORACLE_RATIO_MAX.
- H3 (the robot stops intervening once theta is aligned): for active-teach, mean effort in the
  last quarter / first quarter < EFFORT_RATIO_MAX and the paired one-sided t-test last < first.
- H4 (Learning Assist aligns theta faster): Welch one-sided, theta_error_auc learning-assist < static-assist.
- H5 (higher true reward with learning-aware assistance): Welch one-sided, task_cost_total
  learning-assist < static-assist (lower cost is higher reward).

Every p must be below ALPHA. H2-H3 apply to teaching tasks, H4-H5 to assistance tasks.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from midle_cli.learners import paper_expects_h3_to_fail
from midle_cli.reporting.statistics import (
    EFFORT_RATIO_MAX,
    ORACLE_RATIO_MAX,
    RESPONSE_MIN,
    Check,
    Hypothesis,
    number,
    p_check,
    paired_less,
    spread,
    welch_less,
)
from midle_cli.reporting.tables import ASSISTANCE, FAMILY_TASKS, TEACHING, EvaluationTables, FitTables

CLAIMS = {
    "H1": "The dynamics of human learning f_phi, fitted by maximum likelihood, predicts the human's theta_t.",
    "H2": "Active Teach aligns the human's internal model better than Passive Learn and Random, close to Oracle.",
    "H3": "The robot stops intervening once the human's internal model is aligned.",
    "H4": "Learning Assist aligns the human's internal model faster than Static Assist.",
    "H5": "Assistance that accounts for human learning reaches a higher reward under the true theta* (lower task cost).",
    "H6": "Participants taught actively become optimal teleoperators faster than those learning on their own (user study).",
    "H7": "Participants feel they learned faster and understood the robot better when taught actively (survey).",
}
OPERATIONALISATION = {
    "H1": "validation episodes of the model: paired one-sided t-test theta_error < theta_error_reference (p < 0.01); "
          "curve: val_loglik(best epoch) > val_loglik(epoch 0) and theta_error(best epoch) < theta_error(epoch 0); "
          f"responds to the robot: on held-out episodes of another robot, slope and correlation of f_phi's predicted against "
          f"the true change of each theta entry over an episode >= {RESPONSE_MIN}",
    "H2": "per-seed mean of theta_error_auc: Welch one-sided t-tests active-teach < passive-learn and active-teach < random "
          f"(p < 0.01 each), and mean(active-teach) / mean(oracle) <= {ORACLE_RATIO_MAX}",
    "H3": f"active-teach, per seed: mean effort_last_quarter / mean effort_first_quarter < {EFFORT_RATIO_MAX} "
          "and paired one-sided t-test effort_last_quarter < effort_first_quarter (p < 0.01)",
    "H4": "per-seed mean of theta_error_auc: Welch one-sided t-test learning-assist < static-assist (p < 0.01)",
    "H5": "per-seed mean of task_cost_total: Welch one-sided t-test learning-assist < static-assist (p < 0.01)",
    "H7": "Likert survey answers per condition (not recorded in demos artifacts)",
}


def _new(hid: str, source: str) -> Hypothesis:
    return Hypothesis(hid, CLAIMS[hid], source, OPERATIONALISATION.get(hid, ""))


def h1(fit: FitTables | None) -> Hypothesis:
    """H1 from a model's validation scores and training curve."""
    h = _new("H1", f"model {fit.id}: validation.parquet, curve.parquet" if fit else "model")
    if fit is None:
        return h.decide("no model artifact was given; fix: `midle fit`, then `midle report --model latest`")
    if not fit.ground_truth:
        return h.decide(f"model {fit.id} was fitted to demos without the true theta (e.g. real data): its theta error cannot be measured")
    v = fit.validation.dropna(subset=["theta_error", "theta_error_reference"])
    test = paired_less(v["theta_error"].to_numpy(), v["theta_error_reference"].to_numpy(), name="theta_error < theta_error_reference",
                       a_label="model", b_label="reference", metric="mean |theta^_t - theta_t| per validation episode",
                       unit="validation episodes")
    s = fit.summary()
    gain = None if s["val_loglik_best"] is None or s["val_loglik_epoch0"] is None else s["val_loglik_best"] - s["val_loglik_epoch0"]
    drop = None if s["theta_error_best"] is None or s["theta_error_epoch0"] is None else s["theta_error_best"] - s["theta_error_epoch0"]
    h.tests = [test]
    h.checks = [p_check(test), Check("val_loglik(best) - val_loglik(epoch 0)", number(gain), ">", 0.0),
                Check("theta_error(best) - theta_error(epoch 0)", number(drop), "<", 0.0)] + response_checks(fit.response)
    return h.decide()


def response_checks(response: dict[str, Any] | None) -> list[Check]:
    """H1's second criterion, "responds to the robot": slope and correlation >= RESPONSE_MIN per theta entry."""
    if response is None:
        return []
    where = f"held-out {response['robot']} robot"
    return [Check(f"response {kind}({name}), {where}", number(value), ">=", RESPONSE_MIN)
            for kind in ("slope", "correlation") for name, value in response[kind].items()]


def _family_gate(h: Hypothesis, ev: EvaluationTables | None, family: str, needs: tuple[str, ...]) -> str | None:
    if ev is None:
        return "no evaluation artifact was given; fix: `midle evaluate`, then `midle report --evaluation latest`"
    if ev.family != family:
        tasks = ", ".join(FAMILY_TASKS[family])
        return f"{h.id} concerns {family} tasks ({tasks}); evaluation {ev.id} is {ev.task or 'unknown'}, a {ev.family} task"
    absent = [b for b in needs if b not in ev.present]
    if absent:
        return f"evaluation {ev.id} has no {', '.join(absent)} baseline (present: {', '.join(ev.present)})"
    return None


def _welch(ev: EvaluationTables, a: str, b: str, metric: str) -> tuple[np.ndarray, np.ndarray, str]:
    return ev.per_seed(a, metric).to_numpy(np.float64), ev.per_seed(b, metric).to_numpy(np.float64), f"per-seed mean {metric}"


def h2(ev: EvaluationTables | None) -> Hypothesis:
    """H2: Active Teach vs Passive Learn and Random (Welch), and its ratio to Oracle."""
    h = _new("H2", f"evaluation {ev.id}: episodes.parquet theta_error_auc" if ev else "evaluation")
    gate = _family_gate(h, ev, TEACHING, ("active-teach",))
    if gate or ev is None:
        return h.decide(gate)
    for other in ("passive-learn", "random"):
        if other in ev.present:
            a, b, metric = _welch(ev, "active-teach", other, "theta_error_auc")
            h.tests.append(welch_less(a, b, name=f"active-teach < {other}", a_label="active-teach", b_label=other, metric=metric))
    missing = [b for b in ("passive-learn", "random", "oracle") if b not in ev.present]
    if missing:
        return h.decide(f"evaluation {ev.id} has no {', '.join(missing)} baseline (present: {', '.join(ev.present)})")
    active, oracle = ev.per_seed("active-teach", "theta_error_auc"), ev.per_seed("oracle", "theta_error_auc")
    ratio = active.mean() / oracle.mean() if oracle.mean() > 0 else float("nan")
    h.checks = [p_check(t) for t in h.tests] + [Check("mean(active-teach) / mean(oracle) of theta_error_auc", number(ratio), "<=",
                                                        ORACLE_RATIO_MAX)]
    h.oracle_spread = spread(oracle.to_numpy(np.float64))  # how far the reference itself moves from seed to seed
    return h.decide()


def h3(ev: EvaluationTables | None) -> Hypothesis:
    """H3: Active Teach's effort falls from the first to the last quarter of the episode."""
    h = _new("H3", f"evaluation {ev.id}: episodes.parquet effort_first_quarter, effort_last_quarter" if ev else "evaluation")
    gate = _family_gate(h, ev, TEACHING, ("active-teach",))
    if gate or ev is None:
        return h.decide(gate)
    last, first = ev.per_seed("active-teach", "effort_last_quarter"), ev.per_seed("active-teach", "effort_first_quarter")
    test = paired_less(last.to_numpy(np.float64), first.to_numpy(np.float64), name="effort_last_quarter < effort_first_quarter",
                       a_label="last quarter", b_label="first quarter", metric="active-teach per-seed mean effort", unit="seeds")
    ratio = last.mean() / first.mean() if first.mean() > 0 else float("nan")
    h.tests = [test]
    h.checks = [Check("mean effort last quarter / first quarter (active-teach)", number(ratio), "<", EFFORT_RATIO_MAX), p_check(test)]
    if first.mean() <= 0:
        return h.decide(f"active-teach exerted no effort in the first quarter of evaluation {ev.id}: 'stops intervening' is undefined")
    learner = (ev.info.get("learner") or {}).get("name")
    if paper_expects_h3_to_fail(ev.task, learner):
        h.operationalisation += " (the paper expects H3 to fail for the threshold learner on the arm)"
    return h.decide()


def _assist(hid: str, ev: EvaluationTables | None, metric: str) -> Hypothesis:
    h = _new(hid, f"evaluation {ev.id}: episodes.parquet {metric}" if ev else "evaluation")
    gate = _family_gate(h, ev, ASSISTANCE, ("learning-assist", "static-assist"))
    if gate or ev is None:
        return h.decide(gate)
    a, b, label = _welch(ev, "learning-assist", "static-assist", metric)
    test = welch_less(a, b, name="learning-assist < static-assist", a_label="learning-assist", b_label="static-assist", metric=label)
    h.tests, h.checks = [test], [p_check(test)]
    return h.decide()


def h4(ev: EvaluationTables | None) -> Hypothesis:
    """H4: Learning Assist aligns theta faster than Static Assist (theta-error AUC)."""
    return _assist("H4", ev, "theta_error_auc")


def h5(ev: EvaluationTables | None) -> Hypothesis:
    """H5: Learning Assist has a lower true task cost than Static Assist."""
    return _assist("H5", ev, "task_cost_total")


def h7() -> Hypothesis:
    """H7 (the survey) cannot be tested: demos hold no questionnaire answers."""
    return _new("H7", "survey").decide("Likert survey answers are not part of any midle artifact")
