"""The robot's command filter: an extended Kalman filter of theta_t through a recurrent f_phi, measured by the human's commands."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch
from conftest import invoke, run_json
from test_episode_starts import as_learner, step_model
from test_gradient_rule import demo_rollout

from midle_cli.draws import Draws
from midle_cli.errors import ArtifactError
from midle_cli.learners import Learner, learner_config
from midle_cli.model import ModelConfig, ModelEnsemble, build_model
from midle_cli.model.belief import CommandFilter, command_filter
from midle_cli.model.forms.rule import EDGE
from midle_cli.planning import Planner, PlannerSettings, PlanningRobot
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.stages.baseline_robots import baseline_robot
from midle_cli.tasks import TASKS, Task, TaskState
from midle_cli.teaching.human import FittedModel, HumanModel, TrueModel, mean_command
from midle_cli.teaching.metrics import episode_summary, step_metrics

PHYSICAL = ["lunar-lander", "robot-arm"]


def exact_model(task: Task, seq_task: Task | None = None):
    """A gradient-step f_phi holding the task learner's own step, started at the task's theta_0, standardised on its demos."""
    _, seq = demo_rollout(seq_task or task, 8, 10)
    model = step_model(task)
    model.set_feature_scale(seq)
    as_learner(model, task, torch.tensor(task.theta_0, dtype=torch.float64))
    return model


def spread_std(task: Task) -> torch.Tensor:
    """The standard deviation of a uniform start jitter of +-demo_theta0_spread."""
    return torch.full((task.layout.dim,), task.demo_theta0_spread / math.sqrt(3.0), dtype=torch.float64)


def step_at(traj, t: int) -> tuple[TaskState, torch.Tensor, TaskState]:
    return (TaskState(traj.x[:, t], traj.phase[:, t], traj.goal[:, t]), traj.u_h[:, t],
            TaskState(traj.x_next[:, t], traj.phase[:, t], traj.goal[:, t]))


def test_the_update_is_the_gaussian_posterior_of_the_linearised_command() -> None:
    """Lunar lander (one theta entry, one command): the update against a hand computation, the slope of u* by finite
    differences of each episode alone and the command's precision from the likelihood's own curvature in u."""
    task = TASKS["lunar-lander"]()
    model = exact_model(task)
    filt = CommandFilter(task, model, torch.tensor([0.25], dtype=torch.float64))
    traj, _ = demo_rollout(task, 3, 2, seed=4)
    state, u_h, _ = step_at(traj, 0)
    b = filt.begin(3)
    got = filt.condition(b, state, u_h)
    h = 1e-6
    slope = torch.zeros(3, dtype=torch.float64)
    for e in range(3):  # one episode moved at a time: a Jacobian that leaked across episodes would show
        up, down = b.theta.clone(), b.theta.clone()
        up[e] += h
        down[e] -= h
        slope[e] = (mean_command(task, up, state) - mean_command(task, down, state))[e, 0] / (2 * h)
    u_star = mean_command(task, b.theta, state)[:, 0]
    delta = 0.01  # log P is quadratic in u, so its curvature from three points is exact
    at = lambda u: task.log_likelihood(b.theta, state, u[:, None])  # noqa: E731
    precision = -(at(u_star + delta) - 2 * at(u_star) + at(u_star - delta)) / delta**2
    prior_var = 0.25**2
    post_var = 1.0 / (1.0 / prior_var + slope**2 * precision)
    post_mean = b.theta[:, 0] + post_var * slope * precision * (u_h[:, 0] - u_star)
    assert torch.allclose(got.theta[:, 0], post_mean, rtol=1e-5, atol=1e-7)
    assert torch.allclose(got.cov[:, 0, 0], post_var, rtol=1e-5)
    assert bool((got.cov[:, 0, 0] < prior_var).all())


def test_on_the_arm_each_episodes_jacobians_are_its_own_by_finite_differences() -> None:
    """Robot arm (four theta entries, three commands, three episodes): the slope J of u* and the covariance F Sigma F' of the
    prediction against central differences, one entry of one episode moved at a time."""
    task = TASKS["robot-arm"]()
    model = exact_model(task)
    filt = CommandFilter(task, model, spread_std(task))
    traj, _ = demo_rollout(task, 3, 2, seed=4)
    state, u_h, next_state = step_at(traj, 0)
    b = filt.begin(3)
    b = b._replace(theta=b.theta + torch.tensor([[0.0, 0.0, 0.0, 0.0], [-0.05, 0.03, 0.02, -0.03], [0.05, 0.03, -0.04, 0.02]]))
    _, J, _ = filt._measure(b.theta, state)
    features = model.features(state.x, u_h, next_state.x, state.goal)
    slope, F = torch.zeros(3, task.m, 4, dtype=torch.float64), torch.zeros(3, 4, 4, dtype=torch.float64)
    for e in range(3):
        for j in range(4):
            up, down = b.theta.clone(), b.theta.clone()
            up[e, j] += 1e-6
            down[e, j] -= 1e-6
            slope[:, :, j] += ((mean_command(task, up, state) - mean_command(task, down, state)) / 2e-6) * (torch.arange(3) == e)[:, None]
            up[e, j] += 1e-2 - 1e-6  # f_phi's state is float32: a wider step
            down[e, j] -= 1e-2 - 1e-6
            moved = [model.advance(model.state_at(b.state, th), features)[0] for th in (up, down)]
            F[e, :, j] = (moved[0] - moved[1])[e] / 2e-2
    assert torch.allclose(J, slope, rtol=1e-5, atol=1e-8)
    cov = torch.diag_embed(torch.tensor([0.01, 0.02, 0.03, 0.04], dtype=torch.float64)).expand(3, -1, -1)
    predicted = filt.predict(b._replace(cov=cov), state, u_h, next_state)
    low, high = torch.tensor(task.layout.low, dtype=torch.float64), torch.tensor(task.layout.high, dtype=torch.float64)
    held = torch.minimum(predicted.theta - low, high - predicted.theta) <= 1.5 * EDGE * (high - low)
    assert 0 < int(held.sum()) < held.numel() - 1  # this step takes one entry to its bound: both kinds of row are checked
    F = torch.where(held[..., None], torch.eye(4, dtype=torch.float64), F)
    got = predicted.cov
    assert torch.allclose(got, F @ cov @ F.transpose(1, 2), rtol=1e-3, atol=1e-6)


def test_a_prediction_in_one_pass_is_the_move_and_its_later_spread_to_the_bit() -> None:
    task = TASKS["robot-arm"]()
    model = exact_model(task)
    filt = CommandFilter(task, model, spread_std(task))
    traj, _ = demo_rollout(task, 3, 4, seed=2)
    one, two = filt.begin(3), filt.begin(3)
    for t in range(4):
        state, u_h, next_state = step_at(traj, t)
        one = filt.predict(filt.condition(one, state, u_h), state, u_h, next_state)
        two = filt.spread(filt.move(filt.condition(two, state, u_h), state, u_h, next_state))
        assert torch.equal(one.theta, two.theta) and torch.equal(one.cov, two.cov) and torch.equal(one.state.z, two.state.z)
        assert one.motion is None and not one.state.z.requires_grad and not one.theta.requires_grad


def test_an_entry_held_at_its_bound_keeps_its_variance() -> None:
    """f_phi's clip has no derivative; the filter passes it straight through, so the entry can still be corrected later."""
    task = TASKS["lunar-lander"]()
    model = exact_model(task)
    with torch.no_grad():
        model.gain.fill_(50.0)  # a step so large that theta lands on a bound
    filt = CommandFilter(task, model, torch.tensor([0.25], dtype=torch.float64))
    traj, _ = demo_rollout(task, 4, 2, seed=1)
    b = filt.predict(filt.begin(4), *step_at(traj, 0)[:2], step_at(traj, 0)[2])
    low, high = task.layout.low[0], task.layout.high[0]
    at_bound = (b.theta[:, 0] - low < 1e-3) | (high - b.theta[:, 0] < 1e-3)
    assert bool(at_bound.any())
    assert bool((b.cov[at_bound, 0, 0] > 0.2**2).all())


@pytest.mark.parametrize("name", PHYSICAL)
def test_people_who_start_apart_are_tracked_better_by_the_filter(name: str) -> None:
    """Episodes whose theta_0 spreads as the demos': f_phi with the learner's own step, from the shared start, tracks theta_t
    with a mean error several times the filter's, which reads each person's start from their commands."""
    task = TASKS[name]()
    model = exact_model(task)
    g = torch.Generator().manual_seed(11)
    E = 24
    state, theta0 = task.initial(E, g, demo=True)
    learner = Learner(task, learner_config(task, None))
    traj = rollout(task, learner, RandomCorrection(task, task.assist_scale, g), state, theta0, task.steps, 0.5, g)
    errors = {}
    for label, filt in (("recurrence", None), ("filter", CommandFilter(task, model, spread_std(task)))):
        tracker = FittedModel(task, model, filt)
        s = tracker.begin(theta0)
        err = []
        for t in range(task.steps):
            err.append((tracker.theta(s) - traj.theta[:, t]).abs().mean())
            state_t, u_h_t, next_t = step_at(traj, t)
            s = tracker.observe(s, state_t, u_h_t, u_h_t, next_t)
        errors[label] = float(torch.stack(err).mean())
    assert errors["filter"] < 0.6 * errors["recurrence"], errors


def test_a_start_known_exactly_leaves_f_phi_as_it_is() -> None:
    """A prior spread near 0: the filter's theta^_t is f_phi's own recurrence."""
    task = TASKS["robot-arm"]()
    model = exact_model(task)
    traj, _ = demo_rollout(task, 5, 12, seed=2)
    plain, filtered = FittedModel(task, model), FittedModel(task, model, CommandFilter(task, model, torch.full((4,), 1e-7, dtype=torch.float64)))
    start = torch.zeros(5, 4, dtype=torch.float64)  # a fitted model starts from its own theta_0
    p, f = plain.begin(start), filtered.begin(start)
    for t in range(12):
        state, u_h, next_state = step_at(traj, t)
        with torch.no_grad():
            p, f = plain.observe(p, state, u_h, u_h, next_state), filtered.observe(f, state, u_h, u_h, next_state)
        assert torch.allclose(p.theta.double(), f.theta, atol=1e-5)


def test_the_covariance_stays_symmetric_positive_and_theta_in_its_bounds() -> None:
    task = TASKS["robot-arm"]()
    model = exact_model(task)
    filt = CommandFilter(task, model, torch.full((4,), 0.3, dtype=torch.float64))
    traj, _ = demo_rollout(task, 6, 20, seed=3)
    b = filt.begin(6)
    low, high = torch.tensor(task.layout.low, dtype=torch.float64), torch.tensor(task.layout.high, dtype=torch.float64)
    for t in range(20):
        b = filt.observe(b, *step_at(traj, t))
        assert torch.allclose(b.cov, b.cov.transpose(1, 2), atol=1e-12)
        assert bool((torch.linalg.eigvalsh(b.cov) > -1e-12).all())
        assert bool(((b.theta >= low) & (b.theta <= high)).all())
    assert float(torch.diagonal(b.cov, dim1=1, dim2=2).max()) < 0.3**2  # the commands told it something


def test_a_start_block_that_is_not_a_spread_is_an_artifact_error() -> None:
    task = TASKS["lunar-lander"]()
    model = exact_model(task)
    for std in ({"B_omega": float("nan")}, {"B_omega": -0.1}, {"B_psi": 0.2}, None):
        with pytest.raises(ArtifactError, match="start.std"):
            command_filter(task, model, {"start": {"form": "episode", "std": std}})
    spread0 = command_filter(task, model, {"start": {"form": "episode", "std": {"B_omega": 0.0}}})
    assert spread0 is not None and float(spread0.start_std[0]) == pytest.approx(1e-6)  # best epoch 0: the filter is the recurrence


def test_only_a_recurrent_model_fitted_with_a_start_per_episode_gets_a_filter() -> None:
    task = TASKS["lunar-lander"]()
    model = exact_model(task)
    block = {"start": {"form": "episode", "episodes": 40, "mean": {"B_omega": 1.0}, "std": {"B_omega": 0.29}}}
    filt = command_filter(task, model, block)
    assert isinstance(filt, CommandFilter) and torch.allclose(filt.start_std, torch.tensor([0.29], dtype=torch.float64))
    assert command_filter(task, model, {}) is None  # one shared start: f_phi's own recurrence
    layout = task.layout
    transformer = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex))
    assert command_filter(task, transformer, block) is None
    assert command_filter(task, ModelEnsemble([model, exact_model(task)]), block) is None
    confident = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="gradient-step", confidence=0.01),
                            task)
    assert command_filter(task, confident, block) is None  # its commands are scored at beta^_t, which the filter does not model


def test_the_planner_filters_observed_steps_and_plans_through_f_phi_alone() -> None:
    """PlanningRobot feeds observed steps to the filter (the covariance shrinks); a planned step moves by f_phi and keeps no covariance."""
    task = TASKS["lunar-lander"]()
    model = exact_model(task)
    fitted = FittedModel(task, model, CommandFilter(task, model, torch.tensor([0.29], dtype=torch.float64)))
    traj, _ = demo_rollout(task, 2, 3, seed=6)
    robot = PlanningRobot(Planner(task, fitted, PlannerSettings(horizon=2, iterations=2), 0.5), fitted.begin(torch.zeros(2, 1)))
    state, u_h, next_state = step_at(traj, 0)
    robot.act(0, state, u_h, traj.theta[:, 0])
    robot.observe(state, u_h, u_h, next_state)
    assert robot.s.cov is not None and float(robot.s.cov.max()) < 0.29**2
    planned = fitted.update(robot.s, state, u_h, u_h, next_state)
    assert planned.cov is None
    expected = FittedModel(task, model).update(robot.s, state, u_h, u_h, next_state)
    assert torch.allclose(planned.theta, expected.theta)


@pytest.mark.slow
def test_on_the_arm_a_planner_with_the_learners_own_rule_but_not_the_persons_start_stays_above_the_oracle() -> None:
    """What the start's uncertainty alone costs the model-predictive teacher (evaluate's people, 5 seeds x 10 episodes).

    f_phi is the learner's exact step. Started where every evaluated person starts it plans as the Oracle does;
    started at the demos' spread of starts (what the filter of a model fitted with a start per episode assumes) it reads
    the start from commands that pin B weakly, and its theta-error AUC stays more than 15 % above the Oracle's.
    """
    task = TASKS["robot-arm"]()
    learner = Learner(task, learner_config(task, None))
    seeds = list(range(5))

    def auc(model: HumanModel, start: Callable[[torch.Tensor], Any]) -> float:
        """Evaluate's theta-error AUC, its episodes and draws, for a planner through ``model`` from ``start(theta_0)``."""
        draws = Draws.blocks(seeds)
        state, theta0 = task.initial(10 * len(seeds), draws, demo=False)
        robot = PlanningRobot(Planner(task, model, PlannerSettings(), 0.5), start(theta0))
        traj = rollout(task, learner, robot, state, theta0, task.steps, 0.5, draws)
        return float(episode_summary(step_metrics(task, traj)).theta_error_auc.mean())

    def exact(std: float) -> FittedModel:
        model = exact_model(task)
        return FittedModel(task, model, CommandFilter(task, model, torch.full((task.layout.dim,), std, dtype=torch.float64)))

    truth, known_start, spread_start = TrueModel(task, learner), exact(1e-6), exact(float(spread_std(task)[0]))
    oracle = auc(truth, learner.init)
    known = auc(known_start, known_start.begin)
    unknown = auc(spread_start, spread_start.begin)
    assert abs(known / oracle - 1.0) < 0.01, (known, oracle)
    assert unknown / oracle > 1.15, (unknown, oracle)


def test_the_filter_refuses_a_prior_that_is_not_a_spread() -> None:
    task = TASKS["lunar-lander"]()
    with pytest.raises(ValueError, match="positive"):
        CommandFilter(task, exact_model(task), torch.tensor([0.0], dtype=torch.float64))


def test_teach_belief_picks_the_robots_belief_and_its_default_keeps_policy_ids(store) -> None:
    run_json("simulate", "--task", "lunar-lander", "--episodes", "10", "--store", str(store))
    fit = run_json("fit", "--epochs", "3", "--set", "fit.arch=gradient-step", "--set", "fit.start=episode", "--store", str(store))
    model = fit["artifact"]["id"]
    teach = ("teach", "--model", model, "--planner", "mpc", "--store", str(store))
    plain = run_json(*teach)
    explicit = run_json(*teach, "--set", "teach.belief=filter")
    recurrence = run_json(*teach, "--set", "teach.belief=model")
    assert explicit["artifact"]["id"] == plain["artifact"]["id"] != recurrence["artifact"]["id"]
    info = lambda art: json.loads((Path(art["artifact"]["path"]) / "policy.json").read_text())  # noqa: E731
    assert "belief" not in info(plain) and info(recurrence)["belief"] == "model"  # the default writes the policy.json of before
    oracle = ("teach", "--model", model, "--planner", "mpc", "--baseline", "oracle", "--store", str(store))
    assert run_json(*oracle)["artifact"]["id"] == run_json(*oracle, "--set", "teach.belief=model")["artifact"]["id"]  # no f_phi read
    task = TASKS["lunar-lander"]()
    spec = {"baseline": "active-teach", "seed": 0, "seeds": [0], "episodes": 2, "alpha": 0.5,
            "model": str(Path(fit["artifact"]["path"]))}
    robots = {name: baseline_robot({**spec, "policy": art["artifact"]["path"], "info": info(art)}, task, torch.ones(2, 1))
              for name, art in (("filter", plain), ("model", recurrence))}
    assert isinstance(robots["filter"].planner.model.belief, CommandFilter)
    assert robots["model"].planner.model.belief is None
    bad = invoke(*teach, "--set", "teach.belief=guess")
    assert bad.exit_code == 2 and "teach.belief must be one of filter, model" in bad.output and "Traceback" not in bad.output


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_predict_adds_the_filters_estimate_and_keeps_f_phis_own(store) -> None:
    """On demos whose people start apart, predict's theta_filtered tracks the true theta better than theta_hat (f_phi's forward)."""
    run_json("simulate", "--task", "lunar-lander", "--episodes", "30", "--store", str(store))
    fit = run_json("fit", "--epochs", "30", "--set", "fit.arch=gradient-step", "--set", "fit.start=episode", "--store", str(store))
    out = run_json("predict", "--model", fit["artifact"]["id"], "--store", str(store))
    folder = Path(out["artifact"]["path"])
    frames = pd.read_parquet(folder / "predictions.parquet")
    info = json.loads((folder / "info.json").read_text())
    assert "theta_filtered" in frames.columns
    assert info["theta_error_filtered"] < 0.8 * info["theta_error"], info
    plain = run_json("fit", "--epochs", "2", "--set", "fit.arch=gradient-step", "--store", str(store))
    shared = run_json("predict", "--model", plain["artifact"]["id"], "--store", str(store))
    assert "theta_filtered" not in pd.read_parquet(Path(shared["artifact"]["path"]) / "predictions.parquet").columns
