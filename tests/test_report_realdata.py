"""The user-study analysis of `midle report`: conditions, ||uH - u*||^2, the repeated-measures model, the paper's ANOVA and H6."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import statsmodels.formula.api as smf
import torch
from report_data import study_demos

from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.coercion import build_task
from midle_cli.reporting import realdata
from midle_cli.tasks import TaskState


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, str, np.ndarray]:
    """Arm demos of 8 participants x 2 strategies where active teaching lowers the distance faster, and each frame's ||uH - u*||^2."""
    store = tmp_path_factory.mktemp("study") / "store"
    aid, noise2 = study_demos(store, effect=1.0, participants=8, steps=16)
    return store, aid, noise2


def run(cli, store: Path, demos: str, *extra: str) -> dict:
    result = cli("report", "--store", str(store), "--demos", demos, "--json", *extra)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


@pytest.mark.parametrize(("condition", "expected"), [
    ("active-teaching/bias-x", ("active-teaching", "bias-x")),
    ("bias-y + no-teaching", ("no-teaching", "bias-y")),
    ("passive-learn", ("no-teaching", "")),
    ("Active-Teach;bias-x;tired", ("active-teaching", "bias-x/tired")),
    ("bias-x", (None, "bias-x")),
    ("no-teaching/active-teaching", (None, "")),
    ("", (None, "")),
])
def test_condition_strings_give_strategy_and_dynamics(condition: str, expected: tuple) -> None:
    assert realdata.parse_condition(condition) == expected


def test_distance_is_the_squared_deviation_from_the_optimal_command(study) -> None:
    store, aid, noise2 = study
    data = demos_io.read(Store(store).load("demos", aid).path)
    frames = realdata.study_frames(data).frames.sort_values("row")
    # study_demos drew uH = u* + noise under each episode's own dynamics (bias-x or bias-y), so d = ||noise||^2;
    # demos store float32 (LeRobot): uH and x carry ~1e-8 rounding, so d agrees to ~1e-6 of the noise's size
    assert np.allclose(frames["distance"].to_numpy(), noise2, rtol=1e-4, atol=1e-10)
    assert not np.allclose(frames["distance"].to_numpy(), np.roll(noise2, 1), rtol=1e-4, atol=1e-10)
    assert set(frames["dynamics"]) == {"bias-x", "bias-y"} and list(frames["stage"].iloc[:16]) == ["first"] * 8 + ["second"] * 8


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_anova_and_h6_agree_with_statsmodels_fitted_directly(cli, study) -> None:
    store, aid, noise2 = study
    out = run(cli, store, aid)
    us = out["user_study"]
    assert us["status"] == "analysed" and us["units"] == 32 and us["dynamics"] == ["bias-x", "bias-y"]
    frames = _distances_from_parquet(store / "demos" / aid)
    assert np.allclose(frames["distance"], noise2, rtol=1e-4, atol=1e-10)
    units = frames.groupby(["participant", "strategy", "dynamics", "stage"], as_index=False)["distance"].mean()
    formula = ("distance ~ C(strategy, Sum, levels=['active-teaching', 'no-teaching'])"
               " * C(stage, Sum, levels=['first', 'second'])")
    cell_means = units.groupby(["strategy", "stage"])["distance"].mean()
    units["distance"] /= units["distance"].std()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = smf.mixedlm(formula, units, groups=units["dynamics"]).fit(reml=True)
    for term in us["anova"]["terms"]:
        index = {"strategy": 1, "stage": 2, "strategy:stage": 3}[term["term"]]
        z = fit.fe_params.iloc[index] / fit.bse_fe.iloc[index]
        assert term["F"] == pytest.approx(z**2, rel=1e-6) and term["df_num"] == 1 and term["df_denom"] == 32 - 4
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        crossed = smf.mixedlm(formula, units, groups=np.ones(len(units)), re_formula="0",
                              vc_formula={"participant": "0 + C(participant)", "dynamics": "0 + C(dynamics)"}).fit(reml=True)
    z = crossed.fe_params.iloc[3] / crossed.bse_fe.iloc[3]
    rm = us["repeated_measures"]
    assert rm["random_effects"] == ["dynamics", "participant"] and rm["terms"][2]["F"] == pytest.approx(z**2, rel=1e-6)
    h6 = next(h for h in out["hypotheses"] if h["id"] == "H6")
    assert h6["verdict"] == "supported" and h6["p_value"] < 0.01 and h6["effect"]["estimate"] < 0
    assert h6["p_value"] == rm["terms"][2]["p_value"] and h6["tests"][1]["p_value"] == us["anova"]["terms"][0]["p_value"]
    cells = {(c["strategy"], c["stage"]): c for c in us["cells"]}
    for key, cell in cells.items():
        assert cell["mean"] == pytest.approx(cell_means[key], rel=1e-9) and cell["n"] == 8
    assert cells[("active-teaching", "second")]["mean"] < cells[("no-teaching", "second")]["mean"]
    assert {f["file"] for f in out["figures"]} == {"figures/user_study.png", "figures/user_study_trajectories.png"}


def _distances_from_parquet(folder: Path) -> pd.DataFrame:
    """Per frame, straight from the demos' Parquet files: ||uH - u*||^2 with u* under each episode's dynamics."""
    frames = pq.read_table(folder / "data/chunk-000/file-000.parquet").to_pandas()
    episodes = pq.read_table(folder / "meta/episodes/chunk-000/file-000.parquet").to_pandas().set_index("episode_index")
    frames = frames.join(episodes[["participant", "condition", "length"]], on="episode_index")
    frames[["strategy", "dynamics"]] = frames["condition"].str.split("/", expand=True)
    frames["stage"] = np.where(frames["frame_index"] < frames["length"] / 2, "first", "second")
    frames["distance"] = 0.0
    for dynamics, group in frames.groupby("dynamics"):
        task = build_task("robot-arm", {"condition": dynamics})
        x, goal, u_h = (torch.tensor(np.stack(group[c].to_numpy()), dtype=torch.float64) for c in ("observation.state",
                                                                                                    "observation.goal", "action"))
        state = TaskState(x, torch.zeros(len(group), dtype=torch.int64), goal)
        frames.loc[group.index, "distance"] = (u_h - task.optimal_action(state)).square().sum(-1).numpy()
    return frames


def test_no_teaching_effect_is_not_supported(cli, store: Path) -> None:
    aid, _ = study_demos(store, effect=0.0, participants=8, steps=16, seed=3)
    h6 = next(h for h in run(cli, store, aid, "--format", "json")["hypotheses"] if h["id"] == "H6")
    assert h6["verdict"] == "not supported" and h6["p_value"] > 0.01


def test_demos_without_strategy_conditions_skip_the_section_with_a_note(cli, store: Path) -> None:
    aid, _ = study_demos(store, effect=1.0, participants=2, steps=6, conditions=False)
    out = run(cli, store, aid)
    assert out["user_study"]["status"] == "skipped" and "conditions found: 'bias-x', 'bias-y'" in out["user_study"]["reason"]
    assert any(n.startswith(f"user study skipped: demos {aid} has no episode whose condition") for n in out["notes"])
    h6 = next(h for h in out["hypotheses"] if h["id"] == "H6")
    assert h6["verdict"] == "not testable" and "no-teaching / active-teaching" in h6["reason"]
    md = (store / "report" / out["id"] / "report.md").read_text()
    assert "## User study (real-data analysis)\n\nSkipped: demos" in md and "user_study.png" not in md


def test_a_single_strategy_gives_curves_but_no_anova(tmp_path: Path) -> None:
    store = tmp_path / "store"
    aid, _ = study_demos(store, effect=1.0, participants=2, steps=6)
    data = demos_io.read(Store(store).load("demos", aid).path)
    data.episodes["condition"] = [c.replace("active-teaching", "no-teaching") for c in data.episodes["condition"]]
    out, frames = realdata.analyse(data, "demos x")
    assert out["status"] == "analysed" and out["anova"] is None and frames is not None
    assert out["reason"] == "only no-teaching present: the models need both no-teaching and active-teaching"
    assert realdata.h6(out, "demos x").verdict == "not testable"
