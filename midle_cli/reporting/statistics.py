"""Hypothesis-test records and the scipy tests behind them.

Every number comes from scipy: Welch's two-sample t-test (``scipy.stats.ttest_ind`` with
``equal_var=False``) and the paired t-test (``scipy.stats.ttest_rel``), one-sided in the direction
the hypothesis claims; the effect is the difference of means with the two-sided 95% confidence
interval of the same test (``TtestResult.confidence_interval``). A test that cannot be computed
(fewer than two values in a group, no variation, NaN values) says why instead of giving p = NaN.

The criteria are fixed here, before any data are seen, and recorded in stats.json; they are not
settings, so no run can loosen them to make a verdict pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

ALPHA = 0.01
"""Significance level of every one-sided test (H1-H6)."""
CONFIDENCE = 0.95
"""Level of every confidence interval."""
ORACLE_RATIO_MAX = 1.5
RESPONSE_MIN = 0.8
"""H1's second criterion: slope and correlation of f_phi's predicted against the true change of each theta entry (issue target)."""
"""H2: mean theta-error AUC of Active Teach may be at most this multiple of Oracle's."""
EFFORT_RATIO_MAX = 0.3
"""H3: mean effort in the last quarter must be below this fraction of the first quarter's."""

SUPPORTED, NOT_SUPPORTED, NOT_TESTABLE = "supported", "not supported", "not testable"


def number(value: Any) -> float | None:
    """A finite float, or None for NaN/inf/None (JSON has no NaN)."""
    if value is None:
        return None
    out = float(value)
    return out if math.isfinite(out) else None


@dataclass
class Effect:
    """A difference of means (a - b) with its confidence interval."""

    description: str
    estimate: float | None
    ci_low: float | None
    ci_high: float | None
    confidence: float = CONFIDENCE


@dataclass
class TestResult:
    """One statistical test of a hypothesis: what was compared, with which test, and the result."""

    name: str
    test: str
    alternative: str
    a: str
    b: str
    n_a: int
    n_b: int
    n: int
    mean_a: float | None = None
    mean_b: float | None = None
    statistic: float | None = None
    df: float | None = None
    p_value: float | None = None
    effect: Effect | None = None
    reason: str | None = None

    @property
    def computable(self) -> bool:
        """Whether the test gave a p-value."""
        return self.p_value is not None


@dataclass
class Check:
    """One criterion of a verdict: value (relation) threshold; None when the value could not be computed."""

    name: str
    value: float | None
    relation: str
    threshold: float
    passed: bool | None = None

    def __post_init__(self) -> None:
        if self.value is not None and self.passed is None:
            ops = {"<": self.value < self.threshold, "<=": self.value <= self.threshold, ">": self.value > self.threshold,
                   ">=": self.value >= self.threshold}
            self.passed = bool(ops[self.relation])


@dataclass
class Hypothesis:
    """A hypothesis of the paper with its operationalisation, tests, checks and verdict."""

    id: str
    claim: str
    source: str
    operationalisation: str
    verdict: str = NOT_TESTABLE
    reason: str = ""
    tests: list[TestResult] = field(default_factory=list)
    checks: list[Check] = field(default_factory=list)
    per_evaluation: list[dict[str, Any]] | None = None
    """When pooled over several evaluations: each one's id, verdict, first p-value and reason (None: one evaluation)."""
    oracle_spread: dict[str, Any] | None = None
    """H2: the Oracle's own per-seed theta-error AUC relative to its mean (``spread``), shown beside the ratio to it."""

    def decide(self, missing: str | None = None) -> Hypothesis:
        """Set the verdict from the checks: all passed -> supported; one failed -> not supported; else not testable."""
        if missing:
            self.verdict, self.reason = NOT_TESTABLE, missing
            return self
        if not self.checks or any(c.value is None for c in self.checks):
            blocked = [t.reason for t in self.tests if t.reason] or [f"{c.name} could not be computed" for c in self.checks if c.value is None]
            self.verdict, self.reason = NOT_TESTABLE, "; ".join(blocked) or "nothing to test"
            return self
        failed = [c for c in self.checks if not c.passed]
        self.verdict = NOT_SUPPORTED if failed else SUPPORTED
        shown = failed or self.checks
        self.reason = ("failed: " if failed else "all criteria met: ") + "; ".join(
            f"{c.name} = {c.value:.4g} (needs {c.relation} {c.threshold:g})" for c in shown
        )
        return self

    def as_json(self) -> dict[str, Any]:
        """The stats.json form: the first test's fields at the top, every test and check below."""
        first = self.tests[0] if self.tests else None
        return {
            "id": self.id, "claim": self.claim, "source": self.source, "operationalisation": self.operationalisation,
            "verdict": self.verdict, "reason": self.reason,
            "test": first.test if first else None,
            "effect": _effect_json(first.effect) if first else None,
            "statistic": first.statistic if first else None,
            "df": first.df if first else None,
            "p_value": first.p_value if first else None,
            "n": first.n if first else None,
            "tests": [_test_json(t) for t in self.tests],
            "checks": [vars(c).copy() for c in self.checks],
            **({"per_evaluation": self.per_evaluation} if self.per_evaluation is not None else {}),
            **({"oracle_spread": self.oracle_spread} if self.oracle_spread is not None else {}),
        }


def _effect_json(effect: Effect | None) -> dict[str, Any] | None:
    return None if effect is None else vars(effect).copy()


def _test_json(t: TestResult) -> dict[str, Any]:
    out = {k: v for k, v in vars(t).items() if k != "effect"}
    out["effect"] = _effect_json(t.effect)
    out["computable"] = t.computable
    return out


def _blocked(values: dict[str, np.ndarray], minimum: int, unit: str) -> str | None:
    for label, v in values.items():
        if len(v) < minimum:
            return f"{label} has {len(v)} {unit}; a test needs at least {minimum}"
        if not np.isfinite(v).all():
            return f"{label} has {int((~np.isfinite(v)).sum())} non-finite {unit}"
    return None


def welch_less(a: np.ndarray, b: np.ndarray, *, name: str, a_label: str, b_label: str, metric: str, unit: str = "seeds") -> TestResult:
    """One-sided Welch t-test that mean(a) < mean(b), with the two-sided CI of mean(a) - mean(b)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    out = TestResult(name, "Welch two-sample t-test, one-sided (scipy.stats.ttest_ind, equal_var=False, alternative='less')",
                     "less", a_label, b_label, len(a), len(b), len(a) + len(b),
                     mean_a=number(a.mean()) if len(a) else None, mean_b=number(b.mean()) if len(b) else None)
    out.reason = _blocked({a_label: a, b_label: b}, 2, unit)
    if out.reason is None and a.std() == 0 and b.std() == 0:
        out.reason = f"{metric} does not vary across {unit} in either {a_label} or {b_label}: the t statistic is undefined"
    if out.reason is not None:
        return out
    one = stats.ttest_ind(a, b, equal_var=False, alternative="less")
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(CONFIDENCE)
    out.statistic, out.df, out.p_value = number(one.statistic), number(one.df), number(one.pvalue)
    out.effect = Effect(f"mean({a_label}) - mean({b_label}) of {metric}", number(a.mean() - b.mean()), number(ci.low), number(ci.high))
    return out


def paired_less(a: np.ndarray, b: np.ndarray, *, name: str, a_label: str, b_label: str, metric: str, unit: str) -> TestResult:
    """One-sided paired t-test that mean(a - b) < 0, with the two-sided CI of the mean difference."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    out = TestResult(name, "paired t-test, one-sided (scipy.stats.ttest_rel, alternative='less')", "less",
                     a_label, b_label, len(a), len(b), len(a),
                     mean_a=number(a.mean()) if len(a) else None, mean_b=number(b.mean()) if len(b) else None)
    out.reason = _blocked({a_label: a, b_label: b}, 2, unit)
    if out.reason is None and np.ptp(a - b) == 0:
        out.reason = f"the paired differences {a_label} - {b_label} of {metric} are all equal: the t statistic is undefined"
    if out.reason is not None:
        return out
    one = stats.ttest_rel(a, b, alternative="less")
    ci = stats.ttest_rel(a, b).confidence_interval(CONFIDENCE)
    out.statistic, out.df, out.p_value = number(one.statistic), number(one.df), number(one.pvalue)
    out.effect = Effect(f"mean({a_label} - {b_label}) of {metric}", number((a - b).mean()), number(ci.low), number(ci.high))
    return out


def p_check(test: TestResult) -> Check:
    """The criterion 'p < ALPHA' of a test (value None when the test could not be computed)."""
    return Check(f"p({test.name})", test.p_value, "<", ALPHA)


def mean_ci(values: np.ndarray) -> tuple[float | None, float | None, float | None]:
    """(mean, low, high): the mean with its two-sided t-interval (scipy.stats.t.interval); bounds None below 2 values."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return None, None, None
    if len(v) < 2:
        return number(v.mean()), None, None
    if v.std() == 0:
        return number(v.mean()), number(v.mean()), number(v.mean())
    low, high = stats.t.interval(CONFIDENCE, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    return number(v.mean()), number(low), number(high)


def spread(values: np.ndarray) -> dict[str, Any] | None:
    """How a baseline's per-seed values spread, relative to their mean: None below 2 finite values or at a mean of 0.

    ``std_rel`` is the standard deviation across seeds (ddof 1) over the mean; ``p10_rel`` and ``p90_rel`` the 10th and
    90th percentiles (numpy's linear interpolation) over the mean; ``sem_rel`` the standard error of the mean over the mean.
    A ratio to the mean that lies between p10_rel and p90_rel is one the baseline itself reaches on some seeds.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) < 2 or v.mean() == 0:
        return None
    mean, std = float(v.mean()), float(v.std(ddof=1))
    p10, p90 = np.quantile(v, [0.1, 0.9])
    return {"seeds": len(v), "mean": number(mean), "std_rel": number(std / mean), "p10_rel": number(p10 / mean),
            "p90_rel": number(p90 / mean), "sem_rel": number(std / mean / math.sqrt(len(v)))}


def criteria() -> dict[str, float]:
    """The fixed criteria, as recorded in stats.json."""
    return {"alpha": ALPHA, "confidence": CONFIDENCE, "oracle_ratio_max": ORACLE_RATIO_MAX, "effort_ratio_max": EFFORT_RATIO_MAX,
            "response_min": RESPONSE_MIN}
