"""The user study's two models of the unit means: the repeated-measures mixed model and the paper's ANOVA.

Both fit ``distance ~ strategy * stage`` (sum-to-zero coding; strategy active-teaching vs
no-teaching, stage first vs second half) to one row per participant, strategy, dynamics and stage.

- **Repeated measures** (the test of H6). Each participant is measured in every condition and stage,
  so a participant's units are not independent: random intercepts per participant and per dynamics
  condition, crossed (statsmodels MixedLM with one group and variance components, REML). "Faster"
  is the strategy x stage interaction: the change from the first to the second stage under
  active-teaching minus that change under no-teaching (-4 x the sum-coded interaction
  coefficient), negative when active teaching lowers the distance faster.
- **The paper's ANOVA** (kept for comparison with its F(1, 19) = 12.943): a random intercept per
  dynamics alone, the strategy main effect as its test.

A random effect with a single level (one dynamics, or no participant measured twice) cannot be
estimated and is left out; with none left the fixed effects are fitted by ordinary least squares.
Each term's Wald F(1, df) comes from statsmodels' ``wald_test(use_f=True)``.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pandas as pd

from midle_cli.reporting.statistics import number

ACTIVE = "active-teaching"
TERMS = {"strategy": "C(strategy, Sum, levels=['active-teaching', 'no-teaching'])",
         "stage": "C(stage, Sum, levels=['first', 'second'])"}
FORMULA = f"distance ~ {TERMS['strategy']} * {TERMS['stage']}"
COEFFICIENTS = {"strategy": f"{TERMS['strategy']}[S.{ACTIVE}]", "stage": f"{TERMS['stage']}[S.first]",
                "strategy:stage": f"{TERMS['strategy']}[S.{ACTIVE}]:{TERMS['stage']}[S.first]"}
REPEATED_LABEL = "repeated-measures mixed model (the test of H6: the strategy x stage interaction)"
PAPER_LABEL = "the paper's ANOVA (random intercept per dynamics; its test is the strategy main effect), for comparison"


def repeated_measures(unit_means: pd.DataFrame) -> dict[str, Any]:
    """Fit the crossed participant and dynamics random intercepts; each term's Wald F and the interaction effect."""
    components = {}
    if unit_means.groupby("participant").size().max() > 1:
        components["participant"] = "0 + C(participant)"
    if unit_means["dynamics"].nunique() >= 2:
        components["dynamics"] = "0 + C(dynamics)"
    scale, scaled = _scaled(unit_means)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _fit(scaled, components)
        terms = _terms(result)
    low, high, beta = _coefficient(result, "strategy:stage")
    # statsmodels orders the variance components by name, not as given
    variances = dict(zip(result.model.exog_vc.names, np.asarray(result.vcomp) * scale**2, strict=True)) if components else {}
    kind = (f"MixedLM (REML), crossed random intercepts per {' and per '.join(components)}" if components
            else "OLS (no participant measured twice and one dynamics level: no random effect)")
    return {
        "label": REPEATED_LABEL, "model": kind, "formula": FORMULA, "random_effects": sorted(components),
        "n_obs": int(result.nobs), "n_participants": int(unit_means["participant"].nunique()),
        "n_dynamics": int(unit_means["dynamics"].nunique()),
        "variance_components": {k: number(v) for k, v in variances.items()}, "terms": terms,
        "warnings": sorted({str(w.message).splitlines()[0] for w in caught}),
        "interaction_effect": {"estimate": -4 * beta * scale, "ci_low": -4 * high * scale, "ci_high": -4 * low * scale},
    }


def paper_anova(unit_means: pd.DataFrame) -> dict[str, Any]:
    """The paper's model: a random intercept per dynamics (OLS with one level); each term's Wald F and the strategy effect."""
    groups = sorted(unit_means["dynamics"].unique())
    mixed = len(groups) >= 2
    scale, scaled = _scaled(unit_means)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _fit(scaled, {}, groups=scaled["dynamics"]) if mixed else _fit(scaled, {})
        terms = _terms(result)
    low, high, beta = _coefficient(result, "strategy")
    return {
        "label": PAPER_LABEL,
        "model": "MixedLM (REML), random intercept per dynamics" if mixed else "OLS (one dynamics level: no random effect)",
        "formula": FORMULA, "groups": "dynamics" if mixed else None, "n_obs": int(result.nobs), "n_groups": len(groups),
        "random_effect_variance": number(result.cov_re.iloc[0, 0] * scale**2) if mixed else None,
        "terms": terms, "warnings": sorted({str(w.message).splitlines()[0] for w in caught}),
        "strategy_effect": {"estimate": 2 * beta * scale, "ci_low": 2 * low * scale, "ci_high": 2 * high * scale},
    }


def _scaled(unit_means: pd.DataFrame) -> tuple[float, pd.DataFrame]:
    # fitted in units of the std: F and p do not change, and the optimiser is better conditioned
    scale = float(unit_means["distance"].std()) or 1.0
    return scale, unit_means.assign(distance=unit_means["distance"] / scale)


def _fit(data: pd.DataFrame, components: dict[str, str], groups: pd.Series | None = None) -> Any:
    import statsmodels.formula.api as smf

    if groups is not None:
        return smf.mixedlm(FORMULA, data, groups=groups).fit(reml=True)
    if not components:
        return smf.ols(FORMULA, data).fit()
    # crossed random effects: one group holding every unit, each factor a variance component
    one = np.ones(len(data))
    return smf.mixedlm(FORMULA, data, groups=one, re_formula="0", vc_formula=components).fit(reml=True)


def _coefficient(result: Any, term: str) -> tuple[float, float, float]:
    """(ci_low, ci_high, estimate) of a fixed-effect coefficient, in the fitted (scaled) units."""
    k = list(result.model.exog_names).index(COEFFICIENTS[term])
    low, high = np.asarray(result.conf_int(alpha=0.05))[k]
    return float(low), float(high), float(np.asarray(result.params)[k])


def _terms(result: Any) -> list[dict[str, Any]]:
    names = list(result.model.exog_names)
    out = []
    for label, name in COEFFICIENTS.items():
        r = np.zeros((1, len(result.params)))
        r[0, names.index(name)] = 1.0
        wald = result.wald_test(r, use_f=True, scalar=True)
        out.append({"term": label, "F": number(wald.statistic), "df_num": float(wald.df_num), "df_denom": float(wald.df_denom),
                    "p_value": number(wald.pvalue)})
    return out
