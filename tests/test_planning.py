"""The model-predictive planner: its gradient, its optimum, batching, horizon 0, and the teach/evaluate wiring."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.linalg import solve_discrete_are
from typer.testing import CliRunner

from midle_cli.artifacts import demos as demos_io
from midle_cli.cli import app
from midle_cli.coercion import build_task
from midle_cli.config import resolve
from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.learners import Learner, learner_config
from midle_cli.planning import Planner, PlannerSettings, PlanningRobot
from midle_cli.rollout import rollout
from midle_cli.tasks import TaskState
from midle_cli.teaching.human import StaticModel, TrueModel, mean_command
from midle_cli.teaching.robots import PassiveRobot

f64 = torch.float64


def _start(name: str, episodes: int, seed: int = 0):
    task = build_task(name, {})
    learner = Learner(task, learner_config(task, None))
    draws = Draws.shared(seed)
    state, theta0 = task.initial(episodes, draws, demo=False)
    ls = learner.init(theta0)
    return task, learner, state, ls, learner.act(ls, state, draws)


@pytest.mark.parametrize("name", ["robot-arm", "lunar-lander"])
def test_planned_return_gradient_matches_finite_differences(name: str) -> None:
    task, learner, state, ls, u_h = _start(name, episodes=2)
    planner = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=3), alpha=0.5)
    z = 0.4 * torch.randn(2, 3, task.m, generator=torch.Generator().manual_seed(3), dtype=f64)
    zz = z.clone().requires_grad_(True)
    with torch.enable_grad():
        (grad,) = torch.autograd.grad(planner.predicted_return(ls, state, u_h, zz).sum(), zz)
    numeric = torch.zeros_like(z)
    h = 1e-6
    with torch.no_grad():
        for idx in np.ndindex(*z.shape):
            up, down = z.clone(), z.clone()
            up[idx] += h
            down[idx] -= h
            diff = planner.predicted_return(ls, state, u_h, up) - planner.predicted_return(ls, state, u_h, down)
            numeric[idx] = diff.sum() / (2 * h)
    assert grad.abs().max() > 1e-3  # the plan moves the return, so the check is not of zeros
    assert torch.allclose(grad, numeric, rtol=1e-5, atol=1e-8)


def test_the_human_command_the_planner_predicts_is_the_lq_optimum() -> None:
    # the lander's human regulates x to its goal with gain K(theta) from the DARE: u = -K (x - x_g), K from scipy
    task, learner, state, ls, _ = _start("lunar-lander", episodes=3)
    u = mean_command(task, ls.theta, state)
    for e in range(3):
        model = task.human_model(ls.theta[e : e + 1], TaskState(*(v[e : e + 1] for v in state))).lq
        A, B, Q, R = (getattr(model, k).reshape(getattr(model, k).shape[-2:]).numpy() for k in ("A", "B", "Q", "R"))
        P = solve_discrete_are(A, B, Q, R)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        goal = model.x_goal.reshape(-1).numpy()
        assert np.allclose(u[e].numpy(), -K @ (state.x[e].numpy() - goal), atol=1e-9)


def test_adam_and_cem_reach_the_closed_form_optimum_of_a_one_step_plan() -> None:
    # goal-influence, horizon 1, a static human: J(a) = -(e + B(uH + alpha a))'(...) - R|uH + alpha a|^2 - |alpha a|^2,
    # a least-squares problem in a with the closed-form optimum below
    task = build_task("goal-influence", {"action_bound": 10.0})
    draws = Draws.shared(1)
    state, theta0 = task.initial(4, draws, demo=False)
    u_h = task.sample_action(theta0, state, draws)
    alpha, b, r = 0.5, float(task.B), float(task.R)
    e = state.x + b * u_h - state.goal
    a_star = -(b * alpha * e + r * alpha * u_h) / (b**2 * alpha**2 + r * alpha**2 + alpha**2)
    for settings, tol in ((PlannerSettings(horizon=1, iterations=400, step_size=0.01), 1e-3),
                          (PlannerSettings(horizon=1, iterations=30, method="cem", samples=256, elites=16), 2e-2)):
        planner = Planner(task, StaticModel(task), settings, alpha)
        z = planner.plan(theta0, state, u_h, torch.zeros(4, 1, 3, dtype=f64))
        assert torch.allclose(task.action_bound * z[:, 0], a_star, atol=tol * task.action_bound), settings.method


def test_a_batch_is_planned_as_each_episode_alone() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=3)
    planner = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=4, iterations=6), alpha=0.5)
    start = torch.zeros(3, 4, task.m, dtype=f64)
    together = planner.plan(ls, state, u_h, start)
    for e in range(3):
        one = lambda v, e=e: v[e : e + 1]  # noqa: E731
        alone = planner.plan(type(ls)(one(ls.theta), None), TaskState(*(one(v) for v in state)), one(u_h), one(start))
        assert torch.allclose(together[e : e + 1], alone, atol=1e-10)


def test_both_optimisers_find_a_brute_force_optimum_of_a_two_step_plan() -> None:
    """The lander's true learner, horizon 2, one command: the return over a 61 x 61 grid of plans, searched exhaustively,
    against what adam and cem find from a zero start."""
    task, learner, state, ls, u_h = _start("lunar-lander", episodes=1, seed=4)
    model = TrueModel(task, learner)
    grid = torch.linspace(-1.0, 1.0, 61, dtype=f64)
    z = torch.cartesian_prod(grid, grid).reshape(-1, 2, 1)  # (3721, H, m)
    k = z.shape[0]
    with torch.no_grad():
        j = Planner(task, model, PlannerSettings(horizon=2), 0.5).predicted_return(
            model.repeat(ls, k), TaskState(*(v.repeat_interleave(k, 0) for v in state)), u_h.repeat_interleave(k, 0), z)
    best, where = float(j.max()), z[int(j.argmax())]
    assert best > float(j[k // 2]) + 1e-3  # not intervening (the grid's centre) is clearly worse: the search has to find it
    for settings in (PlannerSettings(horizon=2, iterations=200, step_size=0.05),
                     PlannerSettings(horizon=2, iterations=40, method="cem", samples=256, elites=16)):
        planner = Planner(task, model, settings, 0.5)
        found = planner.plan(ls, state, u_h, torch.zeros(1, 2, 1, dtype=f64))
        with torch.no_grad():
            got = float(planner.predicted_return(ls, state, u_h, found)[0])
        assert got >= best - 1e-4 * abs(best), (settings.method, got, best)  # at least the grid's best (grid step 1/30)
        assert torch.allclose(found[0], where, atol=2.0 / 60 + 1e-6), (settings.method, found, where)


def test_horizon_zero_is_passive_learn() -> None:
    task, learner, state, ls, _ = _start("robot-arm", episodes=3)
    theta0 = ls.theta
    runs = []
    for robot in (PassiveRobot(), PlanningRobot(Planner(task, TrueModel(task, learner), PlannerSettings(horizon=0), 0.5), ls)):
        draws = Draws.shared(5)
        state0, theta0 = task.initial(3, draws, demo=False)
        runs.append(rollout(task, learner, robot, state0, theta0, 12, 0.5, draws))
    for field in ("x", "u_h", "u", "theta"):
        assert torch.equal(getattr(runs[0], field), getattr(runs[1], field)), field


def test_adam_cannot_plan_through_the_likelihood_learner() -> None:
    task = build_task("lunar-lander", {})
    learner = Learner(task, learner_config(task, "likelihood"))
    with pytest.raises(UsageError, match=r"teach.mpc.method=adam cannot plan through the likelihood learner.*teach.mpc.method=cem"):
        Planner(task, TrueModel(task, learner), PlannerSettings(), 0.5)
    Planner(task, TrueModel(task, learner), PlannerSettings(method="cem"), 0.5)  # cem needs no derivative


def test_mpc_settings_come_from_every_layer(tmp_path: Path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text("[teach]\nplanner = \"mpc\"\n[teach.mpc]\nhorizon = 4\niterations = 7\n")
    cfg = resolve("teach", config_file=toml, sets=["teach.mpc.iterations=9"], env={"MIDLE_TEACH__MPC__STEP_SIZE": "0.2"}, uses_learner=False).stage
    assert (cfg.planner, cfg.mpc.horizon, cfg.mpc.iterations, cfg.mpc.step_size) == ("mpc", 4, 9, 0.2)
    with pytest.raises(UsageError, match=r"unknown setting 'teach.mpc.horizn'; valid keys: teach.mpc.horizon"):
        resolve("teach", sets=["teach.mpc.horizn=3"], env={}, uses_learner=False)
    with pytest.raises(UsageError, match=r"teach.mpc.horizon must be >= 0, got -1; fix: --set teach.mpc.horizon=10"):
        resolve("teach", sets=["teach.mpc.horizon=-1"], env={}, uses_learner=False)
    with pytest.raises(UsageError, match=r"teach.mpc: expected a table of settings \(teach.mpc.KEY\), got 3"):
        resolve("teach", sets=["teach.mpc=3"], env={}, uses_learner=False)
    with pytest.raises(UsageError, match=r"teach.planner must be one of ppo, mpc, got 'dqn'; fix: --planner ppo"):
        resolve("teach", sets=["teach.planner=dqn"], env={}, uses_learner=False)


def _midle(*args: str) -> dict:
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def _planner_policies(s: tuple[str, str]) -> tuple[list[dict], tuple[str, ...]]:
    """Two small planner policies (active-teach, oracle) in store ``s``, and the evaluate command that runs them."""
    _midle("simulate", "--episodes", "6", "--steps", "6", *s)
    _midle("fit", "--epochs", "1", *s)
    small = ("--planner", "mpc", "--set", "teach.mpc.horizon=2", "--set", "teach.mpc.iterations=2")
    policies = [_midle("teach", "--baseline", b, *small, *s) for b in ("active-teach", "oracle")]
    evaluate = ("evaluate", "--seeds", "2", "--episodes", "2", "--workers", "1", *[f"--policy={p['artifact']['id']}" for p in policies], *s)
    return policies, evaluate


def test_teach_records_a_planner_and_evaluate_runs_it_reproducibly_with_its_planning_time_aside(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path / "store"))
    policies, evaluate = _planner_policies(s)
    small = ("--planner", "mpc", "--set", "teach.mpc.horizon=2", "--set", "teach.mpc.iterations=2")
    folder = Path(policies[1]["artifact"]["path"])
    info = json.loads((folder / "policy.json").read_text())
    assert info["policy_type"] == "mpc" and info["mpc"]["horizon"] == 2 and info["baseline"] == "oracle"
    assert sorted(p.name for p in folder.iterdir()) == ["manifest.json", "policy.json"]  # settings alone, no pickle
    ppo_settings = _midle("teach", "--baseline", "oracle", *small, "--timesteps", "99", *s)
    assert ppo_settings["up_to_date"]  # PPO's settings do not name a planner's policy
    folder = Path(_midle(*evaluate)["artifact"]["path"])
    steps = pd.read_parquet(folder / "steps.parquet")
    assert len(steps[steps.baseline.isin(["active-teach", "oracle"])]) == 2 * 2 * 2 * 6 and "plan_ms" not in steps.columns
    oracle = steps[steps.baseline == "oracle"]
    assert np.allclose(np.stack(oracle.theta), np.stack(oracle.theta_hat)) and (oracle.effort > 0).any()
    manifest = json.loads((folder / "manifest.json").read_text())
    plan_ms = manifest["measured"]["plan_ms"]  # one time per step for each planning baseline, none for the others
    assert sorted(plan_ms) == ["active-teach", "oracle"] and all(len(v) == 6 and min(v) > 0 for v in plan_ms.values())
    first = {p.name: p.read_bytes() for p in folder.iterdir() if p.name != "manifest.json"}
    assert _midle(*evaluate, "--force")["artifact"]["id"] == manifest["id"]
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.name != "manifest.json"} == first  # the same bytes, timings aside


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "manifest.json"}


@pytest.mark.slow  # a whole study or a process of its own: seconds each, `make test-slow`
def test_two_reports_of_one_planner_evaluation_are_byte_identical_and_its_planning_time_is_shown_aside(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path / "store"))
    _, evaluate = _planner_policies(s)
    reports, timings = [], []
    for again in ((), ("--force",)):  # the second evaluation measures its planning anew, under the same id
        evaluation = Path(_midle(*evaluate, *again)["artifact"]["path"])
        plan_ms = json.loads((evaluation / "manifest.json").read_text())["measured"]["plan_ms"]
        report = _midle("report", "--evaluation", evaluation.name, *again, *s)
        folder = tmp_path / "store" / "report" / report["id"]
        measured = json.loads((folder / "manifest.json").read_text())["measured"]["plan_ms"]
        assert measured == {evaluation.name: {b: pytest.approx(float(np.mean(v)), abs=1e-6) for b, v in plan_ms.items()}}
        assert not [n for n in report["notes"] if "planning" in n]
        reports.append(_files(folder))
        timings.append(measured)
    assert {"report.md", "report.html", "stats.json"} <= set(reports[0]) and any(f.endswith(".png") for f in reports[0])
    assert reports[0] == reports[1]  # report.md, stats.json, report.html and the figures: the same bytes
    shown = CliRunner().invoke(app, ["report", "--evaluation", evaluation.name, *s], catch_exceptions=False)
    assert shown.exit_code == 0, shown.stderr
    line = next(x for x in shown.stdout.splitlines() if x.startswith("planning time per episode-step"))
    for baseline, ms in timings[1][evaluation.name].items():
        assert f"{baseline} {ms:.2f} ms" in line


def test_a_job_of_several_seeds_gives_the_numbers_each_seed_gives_alone() -> None:
    from midle_cli.stages.evaluate import run_job

    task = build_task("robot-arm", {"steps": 5})
    spec = {"baseline": "passive-learn", "episodes": 3, "task": {"name": task.name, "steps": 5}, "alpha": 0.5, "physics": "linear",
            "random_scale": None, "policy": None, "info": None, "model": None, "learner": {"name": "prediction-error", "eta": 0.2},
            "people": "demos", "streams": "separate"}  # the defaults: the people's theta_0 come in blocks per seed too
    together = run_job({**spec, "seed": 7, "seeds": [7, 8]})
    alone = [run_job({**spec, "seed": s, "seeds": [s]}) for s in (7, 8)]
    for key in ("theta", "u_h", "x", "episode", "t", "episode:theta_error_auc"):
        assert np.array_equal(together[key], np.concatenate([a[key] for a in alone])), key
    assert together["seed"].tolist() == [7] * 15 + [8] * 15 and together["episode:seed"].tolist() == [7, 7, 7, 8, 8, 8]


def test_rollouts_of_a_planner_that_never_intervenes_are_passive_learns(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path / "store"))
    _midle("simulate", "--task", "robot-arm", "--episodes", "6", "--steps", "6", *s)
    _midle("fit", "--epochs", "1", *s)
    idle = _midle("teach", "--baseline", "active-teach", "--planner", "mpc", "--set", "teach.mpc.horizon=0", *s)["artifact"]["id"]
    small = ("--episodes", "4", "--seed", "5", *s)
    planned = demos_io.read(Path(_midle("simulate", "--policy", idle, *small)["artifact"]["path"]))
    built_in = ("--policy", "passive-learn", "--task", "robot-arm", "--steps", "6")  # a planner's rollouts run on its own task
    passive = demos_io.read(Path(_midle("simulate", *built_in, *small)["artifact"]["path"]))
    assert planned.episodes["policy"] == [idle] * 4
    for column in ("observation.state", "action", "assist.action", "learner.theta"):
        assert np.array_equal(planned.frames[column], passive.frames[column]), column


def test_rollouts_of_a_planner_record_its_corrections(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path / "store"))
    policies, _ = _planner_policies(s)
    oracle = policies[1]["artifact"]["id"]
    data = demos_io.read(Path(_midle("simulate", "--policy", oracle, "--episodes", "3", "--seed", "5", *s)["artifact"]["path"]))
    correction = np.asarray(data.frames["assist.action"]) - np.asarray(data.frames["action"])
    assert data.episodes["policy"] == [oracle] * 3 and np.abs(correction).max() > 1e-3


def _counting(planner: Planner) -> list[bool]:
    """Record, for each predicted return the planner computes, whether it carries a graph (a step is taken from it)."""
    calls: list[bool] = []
    original = planner.predicted_return

    def counted(*args: object) -> torch.Tensor:
        calls.append(torch.is_grad_enabled())
        return original(*args)  # type: ignore[arg-type]

    planner.predicted_return = counted  # type: ignore[method-assign]
    return calls


def test_warm_started_steps_run_warm_iterations_from_the_shifted_plan_and_an_episodes_first_step_runs_iterations() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=2)
    settings = PlannerSettings(horizon=3, iterations=5, warm_iterations=2)
    planner = Planner(task, TrueModel(task, learner), settings, alpha=0.5)
    calls = _counting(planner)
    robot = PlanningRobot(planner, ls)
    robot.act(0, state, u_h, ls.theta)
    assert calls == [True] * 5 + [False]  # the last iterate is scored alone: no backward is taken from it
    first, calls[:] = robot._z, []
    assert first is not None
    a = robot.act(1, state, u_h, ls.theta)
    assert calls == [True] * 2 + [False]
    # the same as a plain two-iteration search from the first plan shifted by one step
    alone = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=3, iterations=2), alpha=0.5)
    shifted = torch.cat([first[:, 1:], torch.zeros_like(first[:, :1])], dim=1)
    assert torch.equal(a, task.action_bound * alone.plan(ls, state, u_h, shifted)[:, 0])


def test_a_search_ahead_plans_between_steps_from_the_predicted_state_and_the_step_keeps_the_better_plan() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=3)
    model = TrueModel(task, learner)
    planner = Planner(task, model, PlannerSettings(horizon=3, iterations=4, warm_iterations=2, ahead=True), alpha=0.5)
    calls = _counting(planner)
    robot = PlanningRobot(planner, ls)
    a = robot.act(0, state, u_h, ls.theta)
    first, calls[:] = robot._z, []
    assert first is not None
    u = u_h + 0.5 * a
    robot.heed(state, u_h, u)  # between steps: two iterations from the shifted plan, at the state the executed u predicts
    assert calls == [True] * 2  # the plans it visits are scored by the step, where they will run
    next_state = task.advance(state, task.next_state(state, u))
    with torch.no_grad():
        guess = model.expect(ls, state, u_h, u, next_state)  # the learner's next theta: no sync comes before this plan
    expected = Planner(task, model, PlannerSettings(horizon=3), alpha=0.5).search(
        guess, next_state, model.command(guess, next_state), torch.cat([first[:, 1:], torch.zeros_like(first[:, :1])], dim=1), 2)
    assert robot._ahead is not None and robot._ahead.shape == (3, 3, 3, task.m) and torch.equal(robot._ahead, expected)
    candidates, calls[:] = robot._ahead, []
    robot.observe(state, u_h, u, next_state)
    assert calls == []  # the search ran once, in heed; observe only moves the model
    ls2 = learner.update(ls, state, u_h, u, next_state.x)
    u_h2 = learner.act(ls2, next_state, Draws.shared(1))
    robot.act(1, next_state, u_h2, ls2.theta)
    assert calls == [False]  # the step only scores the two candidates, in one pass
    with torch.no_grad():
        s = robot.s
        j = torch.stack([planner.predicted_return(s, next_state, u_h2, candidates[:, k]) for k in range(3)], dim=1)
    assert torch.equal(robot._z, candidates[torch.arange(3), j.argmax(1)])


def test_the_best_plan_a_search_visits_is_the_plan_of_the_same_search() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=3)
    planner = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=3), alpha=0.5)
    start = torch.full((3, 3, task.m), 0.3, dtype=f64)
    visited = planner.search(ls, state, u_h, start, 4)
    assert visited.shape == (3, 5, 3, task.m) and torch.equal(visited[:, 0], start)
    assert torch.equal(planner.choose(ls, state, u_h, visited), planner.plan(ls, state, u_h, start, 4))


def test_choosing_between_plans_of_equal_return_keeps_the_first() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=2)
    planner = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=2), alpha=0.5)
    plans = torch.rand(2, 3, 2, task.m, generator=torch.Generator().manual_seed(0), dtype=f64)
    planner.predicted_return = lambda s, state, u_h, z: z[:, 0, 0].round()  # type: ignore[method-assign]
    plans[0, :, 0, 0] = torch.tensor([0.1, 1.2, 0.9])  # returns 0, 1, 1: the second plan, not the third
    plans[1, :, 0, 0] = torch.tensor([2.1, 1.9, 2.2])  # returns 2, 2, 2: the first
    assert torch.equal(planner.choose(ls, state, u_h, plans), plans[[0, 1], [1, 0]])


@pytest.mark.parametrize("model", ["true", "static"])
def test_a_search_ahead_with_a_horizon_of_zero_plans_nothing_and_corrects_nothing(model: str) -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=2)
    human = TrueModel(task, learner) if model == "true" else StaticModel(task)
    robot = PlanningRobot(Planner(task, human, PlannerSettings(horizon=0, ahead=True), alpha=0.5), ls if model == "true" else ls.theta)
    robot.prepare(state)
    a = robot.act(0, state, u_h, ls.theta)
    robot.heed(state, u_h, u_h + 0.5 * a)
    assert torch.equal(a, torch.zeros_like(u_h)) and robot._ahead is None


def test_the_oracles_search_ahead_expects_the_learners_next_theta() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=2)
    model = TrueModel(task, learner)
    u = u_h + 0.3
    next_state = task.advance(state, task.next_state(state, u))
    assert model.observe(ls, state, u_h, u, next_state) is ls  # the Oracle is shown the truth before it acts again
    expected = learner.update(ls, state, u_h, u, next_state.x)
    assert torch.equal(model.expect(ls, state, u_h, u, next_state).theta, expected.theta)
    assert not torch.equal(expected.theta, ls.theta)


@pytest.mark.parametrize("method", ["adam", "cem"])
def test_a_search_stops_once_no_plan_improves_by_the_tolerance_and_never_returns_a_worse_plan(method: str) -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=2)
    planner = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=3, iterations=20, method=method, samples=8, elites=2,
                                                                      tolerance=0.5), alpha=0.5)
    calls = _counting(planner)
    start = torch.zeros(2, 3, task.m, dtype=f64)
    plan = planner.plan(ls, state, u_h, start)
    assert len(calls) == 2  # an iteration gains far less than half the return: the second one stops the search
    with torch.no_grad():
        assert bool((planner.predicted_return(ls, state, u_h, plan) >= planner.predicted_return(ls, state, u_h, start)).all())


@pytest.mark.parametrize(("key", "value", "message"), [("warm_iterations", -1, r"teach.mpc.warm_iterations must be >= 0"),
                                                        ("tolerance", 1.0, r"teach.mpc.tolerance must be in \[0, 1\)")])
def test_warm_iterations_and_tolerance_out_of_range_are_usage_errors(key: str, value: float, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        PlannerSettings(**{key: value}).validate()  # type: ignore[arg-type]


def test_warm_iterations_and_tolerance_at_their_defaults_keep_recorded_settings_and_ids() -> None:
    from midle_cli.identity import recorded

    assert set(recorded(PlannerSettings())) == {"horizon", "iterations", "method", "step_size", "samples", "elites", "effort_weight",
                                               "discount", "warm_start", "seed"}
    assert recorded(PlannerSettings(warm_iterations=1, tolerance=0.01))["warm_iterations"] == 1


def test_a_search_inside_no_grad_still_steps_along_the_gradient() -> None:
    task, learner, state, ls, u_h = _start("robot-arm", episodes=2)
    planner = Planner(task, TrueModel(task, learner), PlannerSettings(horizon=3), alpha=0.5)
    start = torch.zeros(2, 3, task.m, dtype=f64)
    plan, visited = planner.plan(ls, state, u_h, start, 3), planner.search(ls, state, u_h, start, 3)
    assert not torch.equal(visited[:, 1], start)  # the first step moved the plan
    with torch.no_grad():
        assert torch.equal(planner.plan(ls, state, u_h, start, 3), plan)
        assert torch.equal(planner.search(ls, state, u_h, start, 3), visited)
