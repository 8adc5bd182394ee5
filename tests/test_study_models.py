"""The user study's models: the repeated-measures mixed model finds a planted strategy x stage effect, and none where there is none."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
import statsmodels.formula.api as smf
from statsmodels.stats.anova import anova_lm

from midle_cli.reporting import realdata, study_models

STRATEGIES, STAGES, DYNAMICS = ("no-teaching", "active-teaching"), ("first", "second"), ("bias-x", "bias-y")


def unit_means(seed: int, faster: float, participants: int = 10, noise: float = 0.3) -> pd.DataFrame:
    """Every participant in both strategies x both dynamics x both stages, with participant and dynamics offsets.

    The distance falls by 1.0 from the first to the second stage and is 0.8 lower under active teaching
    everywhere (main effects); active teaching's fall is larger by ``faster`` (the interaction; 0: none).
    """
    rng = np.random.default_rng(seed)
    person = rng.normal(0.0, 1.0, participants)
    machine = dict(zip(DYNAMICS, rng.normal(0.0, 0.5, len(DYNAMICS)), strict=True))
    rows = []
    for p in range(participants):
        for strategy in STRATEGIES:
            for dynamics in DYNAMICS:
                for stage in STAGES:
                    active, second = strategy == "active-teaching", stage == "second"
                    mean = 5.0 + person[p] + machine[dynamics] - 1.0 * second - 0.8 * active - faster * active * second
                    rows.append({"participant": f"p{p:02d}", "strategy": strategy, "dynamics": dynamics, "stage": stage,
                                 "distance": mean + noise * rng.standard_normal()})
    return pd.DataFrame(rows)


def interaction(fit: dict) -> dict:
    return next(t for t in fit["terms"] if t["term"] == "strategy:stage")


def test_a_planted_interaction_is_recovered_with_its_size() -> None:
    found, covered, person = 0, 0, []
    for seed in range(20):
        fit = study_models.repeated_measures(unit_means(seed, faster=0.6))
        effect = fit["interaction_effect"]
        person.append(fit["variance_components"]["participant"])
        found += interaction(fit)["p_value"] < 0.01 and effect["estimate"] < 0
        covered += effect["ci_low"] <= -0.6 <= effect["ci_high"]
    # power at this size (effect 0.6, cell noise 0.3, 10 participants) is above 0.99; the 95% interval covers the truth ~19 times in 20
    assert found >= 19 and covered >= 16, (found, covered)
    # the participant offsets were drawn with variance 1 (10 per data set): their estimate averages near it
    assert fit["random_effects"] == ["dynamics", "participant"] and 0.6 < np.mean(person) < 1.4, np.mean(person)


def test_no_interaction_is_reported_on_data_with_strong_main_effects_only() -> None:
    rejections, estimates = 0, []
    for seed in range(20):
        fit = study_models.repeated_measures(unit_means(seed, faster=0.0))
        rejections += interaction(fit)["p_value"] < 0.01
        estimates.append(fit["interaction_effect"]["estimate"])
        strategy = next(t for t in fit["terms"] if t["term"] == "strategy")
        assert strategy["p_value"] < 1e-6  # the main effect is there; only "faster" is absent
    # at alpha 0.01, 3 or more false positives in 20 has probability about 0.001
    assert rejections <= 2 and abs(np.mean(estimates)) < 0.1, (rejections, np.mean(estimates))


def test_interaction_f_equals_the_block_anova_of_a_balanced_design() -> None:
    """Balanced, both variance components positive: REML's residual variance is the block ANOVA's, so the F agree."""
    data = unit_means(4, faster=0.3)
    fit = study_models.repeated_measures(data)
    ols = smf.ols("distance ~ C(participant, Sum) + C(dynamics, Sum) + C(strategy, Sum) * C(stage, Sum)", data).fit()
    table = anova_lm(ols, typ=2)
    assert interaction(fit)["F"] == pytest.approx(table.loc["C(strategy, Sum):C(stage, Sum)", "F"], rel=1e-4)
    second = data[data.stage == "second"].groupby("strategy")["distance"].mean()
    first = data[data.stage == "first"].groupby("strategy")["distance"].mean()
    change = (second - first)["active-teaching"] - (second - first)["no-teaching"]
    assert fit["interaction_effect"]["estimate"] == pytest.approx(change, rel=1e-6)


def test_random_effects_that_cannot_be_estimated_are_left_out() -> None:
    data = unit_means(1, faster=0.6)
    one_dynamics = study_models.repeated_measures(data[data.dynamics == "bias-x"])
    assert one_dynamics["random_effects"] == ["participant"] and one_dynamics["n_dynamics"] == 1
    # every unit its own participant: nobody is measured twice
    alone = data[data.dynamics == "bias-x"].assign(participant=[f"u{i}" for i in range((data.dynamics == "bias-x").sum())])
    ols = study_models.repeated_measures(alone)
    assert ols["random_effects"] == [] and ols["model"].startswith("OLS")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct = smf.ols(study_models.FORMULA, alone.assign(distance=alone.distance / alone.distance.std())).fit()
    index = list(direct.model.exog_names).index(study_models.COEFFICIENTS["strategy:stage"])
    assert interaction(ols)["F"] == pytest.approx((direct.params.iloc[index] / direct.bse.iloc[index]) ** 2, rel=1e-9)


@pytest.mark.parametrize(("faster", "verdict"), [(0.6, "supported"), (0.0, "not supported")])
def test_h6_decides_on_the_interaction_and_shows_the_papers_anova_beside_it(faster: float, verdict: str) -> None:
    data = unit_means(2, faster=faster)
    study = {"status": "analysed", "cells": realdata.cells(data), "repeated_measures": study_models.repeated_measures(data),
             "anova": study_models.paper_anova(data)}
    h6 = realdata.h6(study, "demos x").as_json()
    assert h6["verdict"] == verdict
    faster_test, paper_test = h6["tests"]
    assert faster_test["name"] == "strategy:stage" and faster_test["test"].startswith("repeated-measures mixed model")
    assert paper_test["name"] == "strategy" and paper_test["test"].startswith("the paper's ANOVA")
    # with strong main effects the paper's strategy test is significant either way: it does not test "faster"
    assert paper_test["p_value"] < 0.01 and h6["p_value"] == faster_test["p_value"]
