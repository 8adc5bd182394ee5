"""`midle compare`: the settings and inputs that differ, and the headline numbers, checked against plain computations."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from pipeline_data import copy_store, midle
from scipy import stats

from midle_cli.artifacts import Store


@pytest.fixture
def two_evaluations(study_store, tmp_path: Path) -> tuple[Path, str, str]:
    """The study's store with a second evaluation of the same policies over 3 seeds instead of 2."""
    store = copy_store(study_store[1], tmp_path / "store")
    steps = {s["step"]: s["id"] for s in study_store[2]["steps"]}
    code, out, err = midle("evaluate", "--policy", steps["teach active-teach"], "--policy", steps["teach oracle"], "--seeds", "3",
                           "--episodes", "3", "--workers", "1", "--store", str(store))
    assert code == 0, err
    return store, steps["evaluate"], out["artifact"]["id"]


def plain_auc(path: Path) -> dict[str, tuple[float, float, float, int]]:
    """Per baseline: mean over seeds of each seed's mean AUC, with scipy's 95% t-interval."""
    frame = pq.read_table(path / "episodes.parquet").to_pandas()
    out = {}
    for baseline, rows in frame.groupby("baseline"):
        per_seed = rows.groupby("seed")["theta_error_auc"].mean().to_numpy()
        low, high = stats.t.interval(0.95, len(per_seed) - 1, loc=per_seed.mean(), scale=stats.sem(per_seed))
        out[baseline] = (per_seed.mean(), low, high, len(per_seed))
    return out


def test_compare_two_evaluations_gives_the_auc_with_cis_and_the_differing_settings(two_evaluations, cli) -> None:
    store, first, second = two_evaluations
    code, out, _ = midle("compare", first, second, "--store", str(store))
    assert code == 0 and out["kind"] == "evaluation" and out["ids"] == [first, second]
    assert out["settings"] == {"evaluate.seeds": [2, 3]} and out["lineage"] == {}
    for column, evaluation in enumerate((first, second)):
        for baseline, (mean, low, high, n) in plain_auc(store / "evaluation" / evaluation).items():
            got = out["results"][f"auc {baseline}"][column]
            assert got["seeds"] == n and got["mean"] == pytest.approx(mean, rel=1e-9)
            assert (got["low"], got["high"]) == pytest.approx((low, high), rel=1e-9)
    text = cli("compare", first[:8], second[:8], "--store", str(store)).stdout
    assert "settings that differ" in text and "evaluate.seeds" in text and "inputs that differ: none" in text
    mean, low, high, _ = plain_auc(store / "evaluation" / second)["oracle"]
    row = next(line for line in text.splitlines() if line.startswith("auc oracle"))
    assert f"{mean:.4g} [{low:.4g}, {high:.4g}]" in row


def test_compare_models_shows_lineage_and_fit_numbers(study_store, tmp_path: Path) -> None:
    store = copy_store(study_store[1], tmp_path / "store")
    model = next(s for s in study_store[2]["steps"] if s["step"] == "fit")
    demos = midle("simulate", "--episodes", "6", "--steps", "8", "--seed", "5", "--store", str(store))[1]["artifact"]["id"]
    other = midle("fit", "--demos", demos, "--epochs", "1", "--store", str(store))[1]["artifact"]["id"]
    midle("tag", "small-fit", other, "--store", str(store))
    code, out, _ = midle("compare", model["id"], "small-fit", "--store", str(store))
    study_demos = next(s for s in study_store[2]["steps"] if s["step"] == "simulate")["id"]
    assert code == 0 and out["lineage"] == {"demos": [study_demos, demos]}
    assert out["settings"]["fit.epochs"] == [2, 1]
    small = Store(store).find("model", other).manifest["summary"]
    assert out["results"]["best_epoch"] == [model["summary"]["best_epoch"], small["best_epoch"]]
    assert out["results"]["val_loglik_best"][0] == model["summary"]["val_loglik_best"]


def test_compare_needs_two_artifacts_of_one_kind(two_evaluations) -> None:
    store, first, _ = two_evaluations
    model = midle("ls", "--kind", "model", "--store", str(store))[1]["artifacts"][0]["id"]
    code, _, err = midle("compare", first, model, "--store", str(store))
    assert code == 2 and f"compare needs artifacts of one kind, got {first} (evaluation), {model} (model)" in err
    code, _, err = midle("compare", first, "--store", str(store))
    assert code == 2 and "compare needs two or more artifacts, got 1" in err
