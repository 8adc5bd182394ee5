"""claims/record.py's comparison of a rerun's numbers with its recording, which `make test-slow` asserts for every chain."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from conftest import script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def record():
    """claims/record.py as a module (it is a script, not part of the package)."""
    return script(ROOT / "claims" / "record.py")


def _report(aucs: dict[str, float], fit_error: float | None = 0.2) -> dict:
    summary = [{"baseline": b, "metrics": {"theta_error_auc": {"mean": v, "std": 1.0}, "effort_last_quarter": {"mean": 0.01}}}
               for b, v in aucs.items()]
    return {"evaluation": {"summary": summary}, "fit": None if fit_error is None else {"theta_error_best": fit_error}}


def test_the_numbers_are_each_baselines_auc_the_ratio_to_oracle_and_the_fits_error(record) -> None:
    got = record.numbers(_report({"active-teach": 3.0, "oracle": 2.0, "passive-learn": 9.0}))
    assert got == {"active-teach theta_error_auc": 3.0, "oracle theta_error_auc": 2.0, "passive-learn theta_error_auc": 9.0,
                   "active-teach / oracle theta_error_auc": 1.5, "fit theta_error_best": 0.2}
    assert record.numbers({"evaluation": None, "fit": {"theta_error_best": 0.1}}) == {"fit theta_error_best": 0.1}  # an H1 chain


def test_a_number_within_the_tolerance_passes_and_one_beyond_it_is_named_with_both_values(record) -> None:
    recorded = _report({"active-teach": 3.0, "oracle": 2.0})
    assert record.TOLERANCE == 0.10
    assert record.drift("c/0", recorded, _report({"active-teach": 3.29, "oracle": 2.0})) == []  # +9.7 %, ratio +9.7 %
    moved = record.drift("c/0", recorded, _report({"active-teach": 3.0, "oracle": 1.7}))  # Oracle -15 %: its ratio +17.6 %
    assert moved == ["c/0: oracle theta_error_auc recorded 2, got 1.7 (-15.0%, tolerance 10%)",
                     "c/0: active-teach / oracle theta_error_auc recorded 1.5, got 1.76471 (+17.6%, tolerance 10%)"]
    assert record.drift("c/0", recorded, _report({"active-teach": 3.0, "oracle": 2.0}, fit_error=0.25)) == [
        "c/0: fit theta_error_best recorded 0.2, got 0.25 (+25.0%, tolerance 10%)"]
    assert record.drift("c/0", recorded, _report({"active-teach": 3.0})) == [
        "c/0: oracle theta_error_auc recorded 2, got none", "c/0: active-teach / oracle theta_error_auc recorded 1.5, got none"]


def test_a_recording_perturbed_by_more_than_the_tolerance_fails_and_by_less_does_not(record) -> None:
    """On a real recording: itself passes; its Oracle AUC moved 12 % is named, moved 5 % is not."""
    name = "bayes-step-mpc/0"
    recorded = json.loads(record.recording(name).read_text())
    assert record.drift(name, recorded, recorded) == []
    assert {"learning-assist / oracle theta_error_auc", "static-assist task_cost_total", "fit theta_error_best"} <= set(record.numbers(recorded))
    for factor, named in ((1.12, True), (1.05, False)):
        rerun = copy.deepcopy(recorded)
        oracle = next(e for e in rerun["evaluation"]["summary"] if e["baseline"] == "oracle")
        oracle["metrics"]["theta_error_auc"]["mean"] *= factor
        moved = record.drift(name, recorded, rerun)
        assert any(m.startswith(f"{name}: oracle theta_error_auc recorded ") and "+12.0%" in m for m in moved) == named, moved


def test_a_paper_claims_numbers_are_checked_but_its_p_values_and_effort_ratios_are_not(record) -> None:
    row = {"claim": "H2", "chain": "figure-4/lunar-lander",
           "numbers": "theta-error AUC active-teach 4.97, oracle 1.85, passive-learn 9.08; p = 7.68e-46"}
    h1 = {"claim": "H1", "chain": "figure-3/robot-arm",
          "numbers": "val log-lik/step -38.3 → 3.12, theta error 0.21 → 0.19 (theta^_0 held: 0.37); p = 6.9e-05"}
    h3 = {"claim": "H3", "chain": "figure-4/lunar-lander", "numbers": "Active Teach effort last / first quarter 0.173; p = 1.6e-41"}
    again = [dict(row, numbers=row["numbers"].replace("7.68e-46", "2e-30")), dict(h1, numbers=h1["numbers"].replace("-38.3", "-35")),
             dict(h3, numbers=h3["numbers"].replace("0.173", "0.3"))]
    assert record.paper_drift([row, h1, h3], again) == []  # p-values and H3's ratio may move; -38.3 to -35 is within 10 %
    moved = dict(row, numbers=row["numbers"].replace("oracle 1.85", "oracle 2.1"))
    assert record.paper_drift([row], [moved]) == [f"H2 of figure-4/lunar-lander: recorded '{row['numbers']}', got '{moved['numbers']}' "
                                                 "(tolerance 10%)"]
    assert record.paper_drift([h1], []) == [f"H1 of figure-3/robot-arm: recorded '{h1['numbers']}', got no row"]
    assert record.NUMBER.findall(record.P_VALUE.sub("", h1["numbers"])) == ["-38.3", "3.12", "0.21", "0.19", "0.37"]
    paper = json.loads((record.RECORDED / "paper.json").read_text())["claims"]
    assert record.paper_drift(paper, paper) == [] and any("AUC" in r["numbers"] for r in paper)
