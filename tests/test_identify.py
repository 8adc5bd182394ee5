"""`midle task identify` and the least squares under it: estimates, standard errors, the task file it writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import statsmodels.api as sm
import tomllib

from midle_cli.tasks.identify import identify

A_TRUE = [[1.0, 0.1], [0.0, 0.95]]
B_TRUE = [[0.3, 0.05], [0.1, 0.5]]
PLANT = f"""label = "planar plant"
A = {A_TRUE}
B = {B_TRUE}
w = [0.0, 0.0]
Q = [[1.0, 0.0], [0.0, 1.0]]
R = [[0.2, 0.0], [0.0, 0.2]]
theta = ["B[0,0]", "B[1,1]"]
theta_low = [0.05, 0.05]
theta_high = [1.5, 1.5]
theta_0 = [0.6, 0.9]
goals = [[0.3, 0.0], [0.0, 0.3]]
demo_centre = [0.0, 0.0]
demo_spread = [0.5, 0.5]
start = [0.0, 0.0]
start_spread = [0.05, 0.05]
state_names = ["p", "q"]
state_units = ["m", "m"]
command_names = ["dp", "dq"]
command_units = ["m/s", "m/s"]
assist_scale = 0.3
steps = 30
"""


def run_json(cli, *args: str) -> dict:
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def test_coefficients_and_standard_errors_match_ordinary_least_squares_of_statsmodels() -> None:
    rng = np.random.default_rng(0)
    N, A, B, w = 400, np.array([[0.9, 0.2], [-0.1, 1.0]]), np.array([[0.4, 0.0], [0.1, 0.3]]), np.array([-0.1, 0.05])
    x, u, goal = rng.normal(size=(N, 2)), rng.normal(size=(N, 2)), rng.normal(size=(N, 2)) * 0.5
    x_next = x @ A.T + (u - np.sign(x - goal) * w) @ B.T + 0.01 * rng.normal(size=(N, 2))
    got = identify(x, u, x_next, goal)
    X = np.concatenate([x, u, -np.sign(x - goal)], 1)
    for r in range(2):
        ols = sm.OLS(x_next[:, r], X).fit()
        assert np.allclose(np.concatenate([got.A[r], got.B[r]]), ols.params[:4], atol=1e-12)
        assert np.allclose(np.concatenate([got.se_A[r], got.se_B[r]]), ols.bse[:4], rtol=1e-9)
        assert np.isclose(got.residual_rms[r], np.sqrt(np.mean(ols.resid**2)))
    assert np.allclose(got.w, w, atol=4 * got.se_w.max()) and got.se_w.max() < 0.01
    # the delta-method errors of w against the spread of w over redrawn noise
    draws = []
    for k in range(200):
        noise = 0.01 * np.random.default_rng(k + 1).normal(size=(N, 2))
        draws.append(identify(x, u, x_next - (x_next - x @ A.T - (u - np.sign(x - goal) * w) @ B.T) + noise, goal).w)
    assert np.allclose(np.std(draws, axis=0), got.se_w, rtol=0.25)


def test_constant_commands_are_exit_3_naming_the_rank() -> None:
    x = np.random.default_rng(0).normal(size=(50, 2))
    with pytest.raises(Exception, match=r"demos X: the logged states and commands do not excite every coefficient \(rank 3 of 4\)"):
        identify(x, np.ones((50, 2)), x, source="demos X")


def test_identify_recovers_a_simulated_linear_task_within_5_percent_and_writes_a_task_file_fit_reads(cli, tmp_path) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text(PLANT)
    store = str(tmp_path / "s")
    run_json(cli, "simulate", "--task-file", str(plant), "--episodes", "20", "--set", "simulate.robot=noise", "--store", store)
    out = run_json(cli, "task", "identify", "--out", str(tmp_path / "found.toml"), "--store", store)
    assert not out["bias"] or out["w"] == pytest.approx([0.0, 0.0], abs=0.02)
    for est, true in ((out["A"], A_TRUE), (out["B"], B_TRUE)):
        assert np.abs(np.array(est) - np.array(true)).max() <= 0.05 * np.abs(true).max()
    written = tomllib.loads((tmp_path / "found.toml").read_text())
    assert written["name"] == "linear" and written["state_names"] == ["p", "q"] and written["theta"] == ["B[0,0]", "B[1,1]"]
    assert written["dt"] == pytest.approx(0.2) and np.allclose(written["B"], out["B"])
    fit = run_json(cli, "fit", "--epochs", "1", "--task-file", str(tmp_path / "found.toml"), "--store", store)
    assert fit["task"] == "linear"
    again = cli("task", "identify", "--out", str(tmp_path / "found.toml"), "--store", store)
    assert again.exit_code == 2 and "found.toml exists; fix: --out another file, or --force" in again.stderr


def test_the_bias_form_with_the_smaller_residual_is_chosen_and_each_matches_its_own_least_squares() -> None:
    rng = np.random.default_rng(1)
    N, B, w = 600, np.diag([0.4, 0.3]), np.array([-0.15, 0.05])
    x, goal = rng.normal(size=(N, 2)), rng.normal(size=(N, 2)) * 0.5
    u = -0.8 * (x - goal) + 0.3 * rng.normal(size=(N, 2))  # mostly towards the goal, sometimes away from it
    for form, sign in (("goal", -np.sign(x - goal)), ("command", np.sign(u))):
        x_next = x + (u + sign * w) @ B.T + 0.005 * rng.normal(size=(N, 2))
        got = identify(x, u, x_next, goal, bias="auto")
        other = "command" if form == "goal" else "goal"
        assert got.bias_form == form and set(got.rss) == {"goal", "command"} and got.rss[form] < 0.5 * got.rss[other]
        X = np.concatenate([x, u, sign], 1)
        for r in range(2):
            ols = sm.OLS(x_next[:, r], X).fit()
            assert np.allclose(np.concatenate([got.A[r], got.B[r]]), ols.params[:4], atol=1e-12)
            assert got.rss[form] == pytest.approx(sum(sm.OLS(x_next[:, k], X).fit().ssr for k in range(2)), rel=1e-9)
        assert np.allclose(got.B, B, atol=0.01) and np.allclose(got.w, w, atol=0.01)
        assert identify(x, u, x_next, goal, bias=other).bias_form == other


def test_identify_recovers_the_mujoco_arms_b_within_25_percent_from_the_default_demos(cli, tmp_path) -> None:
    store = str(tmp_path / "s")
    # the default (structured) demo robot turns some executed commands away from the goal; the weak motor loses torque
    # against the direction it is driven, so the bias is read from the command's sign (auto picks it by the residual)
    run_json(cli, "simulate", "--task", "robot-arm", "--physics", "mujoco", "--episodes", "6", "--steps", "60", "--store", store)
    out = run_json(cli, "task", "identify", "--out", str(tmp_path / "arm.toml"), "--store", store)
    assert out["bias"] and out["bias_form"] == "command" and out["rss"]["command"] < out["rss"]["goal"]
    B = np.array(out["B"])
    assert np.abs(np.diag(B) - 0.4).max() <= 0.25 * 0.4, B
    assert np.abs(B - np.diag(np.diag(B))).max() < 0.05 and out["w"][0] == pytest.approx(-0.15, abs=0.25 * 0.15)
    assert abs(out["w"][1]) < 0.02
    goal = run_json(cli, "task", "identify", "--bias-form", "goal", "--out", str(tmp_path / "goal.toml"), "--store", store)
    assert goal["bias_form"] == "goal" and goal["rss"]["goal"] == pytest.approx(out["rss"]["goal"])
    bad = cli("task", "identify", "--bias-form", "sideways", "--out", str(tmp_path / "x.toml"), "--store", store)
    assert bad.exit_code == 2 and "--bias-form must be one of auto, goal, command, got 'sideways'" in bad.stderr
