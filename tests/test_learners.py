"""The paper's and the authors' learners against hand-computed steps; convergence, threshold behaviour, and their ids kept.

The zoo's other families have their own tests (tests/test_learner_zoo.py), and every family the
registry's contract (tests/test_learner_contract.py).
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from midle_cli.errors import UsageError
from midle_cli.learners import Learner, LearnerConfig, LearnerState, learner_config
from midle_cli.rollout import rollout
from midle_cli.settings import Layers
from midle_cli.stages import simulate
from midle_cli.tasks import TaskState
from midle_cli.tasks.goal_influence import GoalInfluence
from midle_cli.tasks.lunar_lander import LunarLander
from midle_cli.tasks.preference_influence import PreferenceInfluence
from midle_cli.tasks.robot_arm import RobotArm

f64 = torch.float64


def lander_step():
    task = LunarLander()
    x = torch.tensor([[0.4, -0.1], [-1.0, 0.3]], dtype=f64)
    state = TaskState(x, torch.zeros(2, dtype=torch.int64), torch.zeros_like(x))
    theta = torch.tensor([[1.0], [0.7]], dtype=f64)
    u_h = torch.tensor([[-0.2], [0.5]], dtype=f64)
    u = torch.tensor([[-0.05], [0.3]], dtype=f64)
    x_next = task.step(state, u).x
    return task, state, theta, u_h, u, x_next


def test_prediction_error_step_by_hand() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    learner = Learner(task, LearnerConfig("prediction-error", eta=0.3))
    new = learner.update(learner.init(theta), state, u_h, u, x_next).theta
    A = torch.tensor([[1.0, 0.2], [0.0, 1.0]], dtype=f64)
    for e in range(2):
        B = torch.tensor([0.0, float(theta[e, 0])], dtype=f64)
        error = A @ state.x[e] + B * u_h[e, 0] - x_next[e]  # the human's prediction error
        expected = theta[e] - 0.3 * 2.0 * error[1] * u_h[e, 0]
        assert torch.allclose(new[e], task.layout.project(expected), rtol=1e-12)


def test_arm_step_scale_multiplies_each_entry_of_a_hand_computed_step() -> None:
    task = RobotArm()
    x = torch.tensor([[0.55, 0.1, 0.2], [0.4, -0.05, 0.2]], dtype=f64)
    goal = torch.tensor([[0.65, 0.0, 0.2], [0.5, -0.15, 0.2]], dtype=f64)
    state = TaskState(x, torch.zeros(2, dtype=torch.int64), goal)
    theta = torch.tensor([[0.7, 0.6, -0.05, 0.02], [0.5, 0.8, 0.1, -0.1]], dtype=f64)
    u_h = torch.tensor([[0.2, -0.15, 0.01], [0.12, -0.2, -0.03]], dtype=f64)
    u = u_h + 0.5 * torch.tensor([[-0.3, 0.1, 0.0], [0.2, 0.3, -0.1]], dtype=f64)
    x_next = task.step(state, u).x
    scale = (40.0, 30.0, 1.0, 2.0)
    learner = Learner(task, LearnerConfig("prediction-error", eta=0.1, step_scale=scale))
    new = learner.update(learner.init(theta), state, u_h, u, x_next).theta
    for e in range(2):
        expected = theta[e].clone()
        for i in range(2):  # axis x, then y: B_i and w_i see only that axis's prediction error
            s = float(torch.sign(x[e, i] - goal[e, i]))
            B, w = float(theta[e, i]), float(theta[e, 2 + i])
            r = float(x[e, i] + B * (u_h[e, i] - s * w) - x_next[e, i])
            expected[i] -= 0.1 * scale[i] * 2.0 * r * (float(u_h[e, i]) - s * w)
            expected[2 + i] -= 0.1 * scale[2 + i] * 2.0 * r * (-B * s)
        assert torch.allclose(new[e], task.layout.project(expected), rtol=1e-12)


def test_an_empty_step_scale_is_the_plain_rule_and_keeps_its_stored_form() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    plain = Learner(task, LearnerConfig("prediction-error", eta=0.3)).update(LearnerState(theta, None), state, u_h, u, x_next)
    ones = Learner(task, LearnerConfig("prediction-error", eta=0.3, step_scale=(1.0,))).update(LearnerState(theta, None), state, u_h, u, x_next)
    assert torch.equal(plain.theta, ones.theta)
    stored = LearnerConfig("prediction-error", eta=0.3).to_json()
    assert stored == {"name": "prediction-error", "eta": 0.3, "epsilon": 0.0, "rule": "prediction-error"}
    assert LearnerConfig(**LearnerConfig("threshold", step_scale=[2.0]).to_json()).step_scale == (2.0,)


def test_a_step_scale_of_the_wrong_size_is_a_usage_error() -> None:
    message = r"learner.step_scale needs 4 values > 0 \(one per theta entry: B_xx, B_yy, w_x, w_y\) or none, got \[1.0, 2.0\]"
    with pytest.raises(UsageError, match=message):
        Learner(RobotArm(), LearnerConfig("prediction-error", step_scale=(1.0, 2.0)))
    with pytest.raises(UsageError, match="learner.step_scale needs 1 values > 0"):
        Learner(LunarLander(), LearnerConfig("prediction-error", step_scale=(0.0,)))


def test_likelihood_step_matches_finite_differences() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    learner = Learner(task, LearnerConfig("likelihood", eta=0.01))
    new = learner.update(learner.init(theta), state, u_h, u, x_next).theta
    h = 1e-6
    for e in range(2):
        grad = []
        for k in range(1):
            d = torch.zeros_like(theta)
            d[e, k] = h
            lp = lambda th, e=e: task.log_likelihood(th, state, u)[e]  # noqa: E731
            grad.append(float((lp(theta + d) - lp(theta - d)) / (2 * h)))
        expected = theta[e] + 0.01 * torch.tensor(grad, dtype=f64)
        assert torch.allclose(new[e], expected, rtol=1e-7, atol=1e-9)


def test_threshold_moves_only_above_epsilon() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    base = Learner(task, LearnerConfig("prediction-error", eta=0.3))
    step = base.gradient_step("prediction-error", theta, state, u_h, u, x_next).norm(dim=-1)
    epsilon = float(step.mean())  # one step below, one above
    assert step.min() < epsilon < step.max()
    thr = Learner(task, LearnerConfig("threshold", eta=0.3, epsilon=epsilon, rule="prediction-error"))
    new = thr.update(thr.init(theta), state, u_h, u, x_next).theta
    small, large = int(step.argmin()), int(step.argmax())
    assert torch.equal(new[small], theta[small])
    assert torch.equal(new[large], base.update(base.init(theta), state, u_h, u, x_next).theta[large])


def test_threshold_never_moves_when_every_step_is_below_epsilon() -> None:
    task = LunarLander()
    cfg = learner_config(task, "threshold", {"epsilon": 1e6})
    state, theta0 = task.initial(20, torch.Generator().manual_seed(0), demo=True)
    traj = rollout(task, Learner(task, cfg), ZeroRobot(), state, theta0, 30, 0.5, torch.Generator().manual_seed(1))
    assert torch.equal(traj.theta, theta0[:, None].expand_as(traj.theta))


def test_bayes_posterior_by_hand() -> None:
    task = GoalInfluence()
    learner = Learner(task, LearnerConfig("bayes", eta=0.5))
    theta = torch.tensor([[0.6, 0.3]], dtype=f64)
    ls = learner.init(theta)
    assert torch.allclose(ls.aux.exp(), torch.tensor([[0.6, 0.3, 0.1]], dtype=f64), atol=1e-5)
    x = torch.tensor([[0.2, 0.0, 0.4]], dtype=f64)
    state = TaskState(x, torch.zeros(1, dtype=torch.int64), torch.tensor([task.trays[task.empty_tray]], dtype=f64))
    u = torch.tensor([[0.3, -0.2, -0.2]], dtype=f64)
    new = learner.update(ls, state, u, u, task.step(state, u).x)
    lik = torch.stack([task.log_likelihood(task.theta_set()[k : k + 1], state, u) for k in range(3)], -1)
    post = ls.aux.exp() * (0.5 * lik).exp()
    post = post / post.sum()
    assert torch.allclose(new.aux.exp(), post, rtol=1e-9)
    assert torch.allclose(new.theta, post[:, :2], rtol=1e-9)


class ZeroRobot:
    def act(self, t, state, u_h, theta):
        return torch.zeros_like(u_h)

    def observe(self, *args):
        return None

    def belief(self):
        return None


@pytest.mark.parametrize("task_cls", [LunarLander, RobotArm])
def test_prediction_error_learner_converges_without_intervention(task_cls) -> None:
    # Once the lander is upright only the human's own command noise excites learning: it takes thousands of steps.
    steps = 1000 if task_cls is LunarLander else 800
    task = task_cls().replace(steps=steps)
    learner = Learner(task, learner_config(task, "prediction-error"))
    state, theta0 = task.initial(32, torch.Generator().manual_seed(0), demo=False)
    traj = rollout(task, learner, ZeroRobot(), state, theta0, steps, 0.5, torch.Generator().manual_seed(1))
    error = (traj.theta - torch.tensor(task.theta_star, dtype=f64)).norm(dim=-1).mean(0)
    assert error[-1] < 0.25 * error[0]
    if task_cls is RobotArm:  # one episode: clearly better, yet twice the error ten episodes leave (room to teach)
        assert 2.0 * error[-1] < error[RobotArm().steps] < 0.9 * error[0]


@pytest.mark.parametrize("task_cls", [LunarLander])
def test_default_learner_improves_visibly_but_slowly_in_one_episode(task_cls) -> None:
    task = task_cls()
    learner = Learner(task, learner_config(task, None))
    state, theta0 = task.initial(64, torch.Generator().manual_seed(0), demo=False)
    traj = rollout(task, learner, ZeroRobot(), state, theta0, task.steps, 0.5, torch.Generator().manual_seed(2))
    error = (traj.theta - torch.tensor(task.theta_star, dtype=f64)).norm(dim=-1).mean(0)
    assert 0.3 * error[0] < error[-1] < 0.9 * error[0]


def test_learner_that_does_not_fit_the_task_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match="learner 'bayes' does not apply to task lunar-lander; valid learners: prediction-error"):
        Learner(LunarLander(), LearnerConfig("bayes"))
    with pytest.raises(UsageError, match="unknown learner 'gradient'"):
        learner_config(LunarLander(), "gradient")


@pytest.mark.parametrize("name", ["likelihood", "prediction-error"])
def test_an_unknown_rule_is_a_usage_error_for_every_learner(name: str) -> None:
    with pytest.raises(UsageError, match=r"learner.rule must be one of prediction-error, likelihood, got 'junk'"):
        LearnerConfig(name=name, rule="junk").validate(LunarLander())


def test_preference_bayes_prior_is_centred_on_theta0() -> None:
    task = PreferenceInfluence()
    learner = Learner(task, learner_config(task, "bayes"))
    ls = learner.init(torch.tensor([task.theta_0], dtype=f64))
    assert math.isclose(float(ls.aux.exp().sum()), 1.0, rel_tol=1e-12)
    assert int(ls.aux.argmax()) == int((task.theta_set() - torch.tensor(task.theta_0)).norm(dim=-1).argmin())


STORED = {  # the JSON form and the `simulate --episodes 3` demos id of every paper / authors' learner, recorded at 1f93629
    ("lunar-lander", "prediction-error"): ('{"name": "prediction-error", "eta": 0.4, "epsilon": 0.0, "rule": "prediction-error"}',
                                           "7da32ac0c2d4b123"),
    ("lunar-lander", "likelihood"): ('{"name": "likelihood", "eta": 0.0002, "epsilon": 0.0, "rule": "prediction-error"}', "d14fd455ad660b0a"),
    ("lunar-lander", "threshold"): ('{"name": "threshold", "eta": 0.4, "epsilon": 0.005, "rule": "prediction-error"}', "21ee3742da19422b"),
    ("robot-arm", "prediction-error"): ('{"name": "prediction-error", "eta": 0.1, "epsilon": 0.0, "rule": "prediction-error", '
                                        '"step_scale": [40.0, 40.0, 1.0, 1.0]}', "1f847cd62b187089"),
    ("robot-arm", "likelihood"): ('{"name": "likelihood", "eta": 0.0002, "epsilon": 0.0, "rule": "prediction-error"}', "a9194ceb5bde1156"),
    ("robot-arm", "threshold"): ('{"name": "threshold", "eta": 0.1, "epsilon": 0.005, "rule": "prediction-error", '
                                 '"step_scale": [40.0, 40.0, 1.0, 1.0]}', "a8b164294cb3a148"),
    ("goal-influence", "bayes"): ('{"name": "bayes", "eta": 0.05, "epsilon": 0.0, "rule": "prediction-error"}', "217903d1cc0cf51a"),
    ("goal-influence", "likelihood"): ('{"name": "likelihood", "eta": 0.002, "epsilon": 0.0, "rule": "prediction-error"}', "d495f284f034eb2b"),
    ("preference-influence", "likelihood"): ('{"name": "likelihood", "eta": 0.01, "epsilon": 0.0, "rule": "prediction-error"}',
                                             "92decedba9670459"),
    ("preference-influence", "bayes"): ('{"name": "bayes", "eta": 0.05, "epsilon": 0.0, "rule": "prediction-error"}', "1cf6293ad8bb5a2f"),
}


@pytest.mark.parametrize(("task_name", "name"), list(STORED), ids=lambda v: str(v))
def test_the_original_learners_keep_their_stored_form_and_demos_ids(task_name: str, name: str) -> None:
    form, demos = STORED[(task_name, name)]
    resolved = simulate.resolve_settings(Layers({"simulate.task": task_name, "learner.name": name, "simulate.episodes": 3}, (), None))
    assert resolved.learner is not None and json.dumps(resolved.learner.to_json()) == form
    assert simulate.demos_id(resolved) == demos


def test_a_simulate_run_gets_the_stored_demos_id(cli, store) -> None:
    out = json.loads(cli("simulate", "--episodes", "3", "--store", str(store), "--json").stdout)
    assert out["artifact"]["id"] == STORED[("lunar-lander", "prediction-error")][1]
