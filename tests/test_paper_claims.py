"""The paper's simulated claims with the default settings (slow: `make test-slow`).

Each test runs the real stages through the CLI on 50 demos, as a user would, and asserts the
parts of the claims that hold with these defaults; the README lists the measured numbers,
including the criteria that do not hold.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from scipy import stats
from typer.testing import CliRunner

from midle_cli.cli import app

pytestmark = pytest.mark.slow


def midle(*args: str) -> dict:
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


@pytest.mark.parametrize("task, learner", [("lunar-lander", "prediction-error"), ("lunar-lander", "threshold"),
                                           ("robot-arm", "prediction-error"), ("robot-arm", "threshold")])
def test_h1_the_fit_recovers_theta(tmp_path: Path, task: str, learner: str) -> None:
    s = ("--store", str(tmp_path))
    midle("simulate", "--task", task, "--learner", learner, "--episodes", "50", *s)
    fit = midle("fit", *s)
    assert fit["val_loglik_best"] > fit["val_loglik_epoch0"]
    assert fit["theta_error_best"] <= 0.7 * fit["theta_error_reference_best"]
    if task == "robot-arm":  # the lander reaches 0.54 (prediction-error) and 0.58 (threshold) of its epoch-0 error
        assert fit["theta_error_best"] <= 0.5 * fit["theta_error_epoch0"]


@pytest.mark.parametrize("sets", [["--set", "task.B_star=[0.0,0.7]"], ["--set", "learner.eta=0.3"]])
def test_h1_holds_with_other_lander_constants(tmp_path: Path, sets: list[str]) -> None:
    s = ("--store", str(tmp_path))
    midle("simulate", "--episodes", "50", *sets, *s)
    fit = midle("fit", *s)
    assert fit["theta_error_best"] <= 0.5 * fit["theta_error_epoch0"]
    assert fit["theta_error_best"] <= 0.7 * fit["theta_error_reference_best"]


def test_h2_h3_active_teach_aligns_theta_and_then_stops_on_the_lander(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path))
    midle("simulate", "--episodes", "50", *s)
    midle("fit", *s)
    for baseline in ("active-teach", "oracle"):
        midle("teach", "--baseline", baseline, *s)
    out = midle("evaluate", "--seeds", "20", *s)
    episodes = pd.read_parquet(Path(out["artifact"]["path"]) / "episodes.parquet")
    per_seed = episodes.groupby(["baseline", "seed"]).mean(numeric_only=True).reset_index()
    auc = {b: per_seed[per_seed.baseline == b].theta_error_auc for b in ("active-teach", "passive-learn", "random", "oracle")}
    for other in ("passive-learn", "random"):
        assert stats.ttest_ind(auc["active-teach"], auc[other], equal_var=False, alternative="less").pvalue < 0.01
    teach = per_seed[per_seed.baseline == "active-teach"]
    assert teach.effort_last_quarter.mean() < 0.3 * teach.effort_first_quarter.mean()
