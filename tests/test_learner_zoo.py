"""The zoo's families against steps computed by hand: closed forms and plain loops over the episodes, not the learners' code."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from midle_cli.errors import UsageError
from midle_cli.learners import Learner, LearnerConfig, learner_config
from midle_cli.learners.forgetting import ForgettingConfig
from midle_cli.learners.huber import HuberConfig
from midle_cli.learners.kalman import KalmanConfig
from midle_cli.tasks import TaskState
from midle_cli.tasks.lunar_lander import LunarLander
from midle_cli.tasks.robot_arm import RobotArm

f64 = torch.float64


def lander_step() -> tuple[LunarLander, TaskState, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two lander episodes at one step: theta = B_omega, commands, executed commands and the true next state."""
    task = LunarLander()
    x = torch.tensor([[0.4, -0.1], [-1.0, 0.3]], dtype=f64)
    state = TaskState(x, torch.zeros(2, dtype=torch.int64), torch.zeros_like(x))
    theta = torch.tensor([[1.0], [0.7]], dtype=f64)
    u_h = torch.tensor([[-0.2], [0.5]], dtype=f64)
    u = torch.tensor([[-0.05], [0.3]], dtype=f64)
    return task, state, theta, u_h, u, task.step(state, u).x


def lander_error(task: LunarLander, x: torch.Tensor, theta: float, u_h: float, x_next: torch.Tensor) -> float:
    """The omega entry of the human's prediction error A x + (0, theta) uH - x' (the psi entry does not depend on theta)."""
    return float(x[1] + theta * u_h - x_next[1])


def arm_step() -> tuple[RobotArm, TaskState, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two arm episodes at one step: theta = (B_xx, B_yy, w_x, w_y), commands, executed commands and the true next state."""
    task = RobotArm()
    x = torch.tensor([[0.55, 0.1, 0.2], [0.4, -0.05, 0.2]], dtype=f64)
    goal = torch.tensor([[0.65, 0.0, 0.2], [0.5, -0.15, 0.2]], dtype=f64)
    state = TaskState(x, torch.zeros(2, dtype=torch.int64), goal)
    theta = torch.tensor([[0.7, 0.6, -0.05, 0.02], [0.5, 0.8, 0.1, -0.1]], dtype=f64)
    u_h = torch.tensor([[0.2, -0.15, 0.01], [0.12, -0.2, -0.03]], dtype=f64)
    u = u_h + 0.5 * torch.tensor([[-0.3, 0.1, 0.0], [0.2, 0.3, -0.1]], dtype=f64)
    return task, state, theta, u_h, u, task.step(state, u).x


def arm_by_hand(state: TaskState, theta: list[float], u_h: list[float], x_next: list[float], e: int) -> tuple[list[float], np.ndarray]:
    """Episode e's in-plane prediction errors r_i (x, y) and the Jacobian H (3 x 4) of the prediction in theta, by hand."""
    r, H = [], np.zeros((3, 4))
    for i in range(2):  # B_i and w_i enter axis i alone: x^_i = x_i + B_i (uH_i - s_i w_i)
        s = float(torch.sign(state.x[e, i] - state.goal[e, i]))
        B, w = theta[i], theta[2 + i]
        r.append(float(state.x[e, i]) + B * (u_h[i] - s * w) - x_next[i])
        H[i, i], H[i, 2 + i] = u_h[i] - s * w, -B * s
    return r, H


def test_decaying_step_slows_as_one_over_one_plus_t_over_tau() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    learner = Learner(task, learner_config(task, "decaying", {"eta": 0.3, "tau": 2.0}))
    ls = learner.init(theta)
    expected = [float(v) for v in theta[:, 0]]
    for t in range(4):  # the same observed step four times: only the rate and theta change
        ls = learner.update(ls, state, u_h, u, x_next)
        for e in range(2):
            error = lander_error(task, state.x[e], expected[e], float(u_h[e, 0]), x_next[e])
            expected[e] = min(max(expected[e] - 0.3 / (1 + t / 2.0) * 2 * error * float(u_h[e, 0]), 0.05), 1.5)
        assert torch.allclose(ls.theta[:, 0], torch.tensor(expected, dtype=f64), rtol=1e-12)
    assert torch.equal(ls.aux, torch.full((2, 1), 4.0, dtype=f64))  # the steps seen


def test_forgetting_adds_the_pull_back_to_theta0() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    theta0 = torch.tensor([[1.2], [0.9]], dtype=f64)
    learner = Learner(task, ForgettingConfig(eta=0.3, forget=0.1))
    ls = learner.init(theta0)._replace(theta=theta)  # learnt some way from theta_0 already
    new = learner.update(ls, state, u_h, u, x_next)
    for e in range(2):
        error = lander_error(task, state.x[e], float(theta[e, 0]), float(u_h[e, 0]), x_next[e])
        step = -0.3 * 2 * error * float(u_h[e, 0])
        assert math.isclose(float(new.theta[e, 0]), float(theta[e, 0]) + step + 0.1 * float(theta0[e, 0] - theta[e, 0]), rel_tol=1e-12)
    assert torch.equal(new.aux, theta0)
    assert torch.allclose(learner.resting(ls), theta + 0.1 * (theta0 - theta), rtol=1e-12)


def test_huber_caps_the_pull_of_an_error_beyond_delta() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    errors = [lander_error(task, state.x[e], float(theta[e, 0]), float(u_h[e, 0]), x_next[e]) for e in range(2)]
    delta = 0.18
    assert abs(errors[0]) <= delta < abs(errors[1])  # one episode inside the quadratic zone, one beyond it
    new = Learner(task, HuberConfig(eta=0.3, delta=delta)).update(Learner(task, HuberConfig()).init(theta), state, u_h, u, x_next)
    for e, r in enumerate(errors):
        pull = 2 * r if abs(r) <= delta else 2 * delta * math.copysign(1.0, r)  # d rho / d r
        assert math.isclose(float(new.theta[e, 0]), float(theta[e, 0]) - 0.3 * pull * float(u_h[e, 0]), rel_tol=1e-12)
    plain = Learner(task, LearnerConfig("prediction-error", eta=0.3)).update(Learner(task, LearnerConfig()).init(theta), state, u_h, u, x_next)
    assert float(new.theta[0, 0]) == pytest.approx(float(plain.theta[0, 0]), rel=1e-12)  # inside delta: prediction-error's step
    assert abs(float(new.theta[1, 0] - theta[1, 0])) < abs(float(plain.theta[1, 0] - theta[1, 0]))


def test_sign_moves_each_entry_by_its_fixed_increment_on_the_arm() -> None:
    task, state, theta, u_h, u, x_next = arm_step()
    scale = (2.0, 2.0, 1.0, 0.5)
    new = Learner(task, learner_config(task, "sign", {"eta": 0.01, "step_scale": scale})).update(
        Learner(task, learner_config(task, "sign")).init(theta), state, u_h, u, x_next).theta
    for e in range(2):
        r, H = arm_by_hand(state, theta[e].tolist(), u_h[e].tolist(), x_next[e].tolist(), e)
        grad = [2 * sum(r[i] * H[i, j] for i in range(2)) for j in range(4)]  # grad of the squared error
        expected = [float(theta[e, j]) - 0.01 * scale[j] * math.copysign(1.0, grad[j]) for j in range(4)]
        assert torch.allclose(new[e], torch.tensor(expected, dtype=f64), rtol=1e-12)


def test_kalman_on_the_lander_is_the_scalar_filter() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    sigma, prior = 0.1, 0.3
    learner = Learner(task, KalmanConfig(noise=sigma, prior_std=prior))
    ls = learner.init(theta)
    P = [prior**2, prior**2]
    mean = [float(v) for v in theta[:, 0]]
    for _ in range(2):  # the second step uses the shrunk variance
        ls = learner.update(ls, state, u_h, u, x_next)
        for e in range(2):
            h = float(u_h[e, 0])  # d x^_omega / d B_omega; x^_psi does not depend on it
            gain = P[e] * h / (P[e] * h * h + sigma**2)
            mean[e] = mean[e] - gain * lander_error(task, state.x[e], mean[e], h, x_next[e])
            P[e] = P[e] * sigma**2 / (P[e] * h * h + sigma**2)
        assert torch.allclose(ls.theta[:, 0], torch.tensor(mean, dtype=f64), rtol=1e-10)
        assert torch.allclose(ls.aux[:, 0, 0], torch.tensor(P, dtype=f64), rtol=1e-10)


def test_kalman_on_the_arm_is_the_extended_filter_by_numpy() -> None:
    task, state, theta, u_h, u, x_next = arm_step()
    sigma, prior, q = 0.05, 0.2, 0.01
    learner = Learner(task, learner_config(task, "kalman", {"noise": sigma, "prior_std": prior, "process_std": q, "eta": 0.8}))
    new = learner.update(learner.init(theta), state, u_h, u, x_next)
    for e in range(2):
        r, H = arm_by_hand(state, theta[e].tolist(), u_h[e].tolist(), x_next[e].tolist(), e)
        innovation = -np.array([r[0], r[1], 0.0])  # x' - x^; x^_z = z + B*_zz uH_z, while x'_z moved by the robot too
        innovation[2] = float(x_next[e, 2]) - (float(state.x[e, 2]) + 0.4 * float(u_h[e, 2]))
        P = prior**2 * np.eye(4)
        S = H @ P @ H.T + sigma**2 * np.eye(3)
        K = P @ H.T @ np.linalg.inv(S)
        expected = np.clip(theta[e].numpy() + 0.8 * K @ innovation, task.theta_low, task.theta_high)
        assert np.allclose(new.theta[e].numpy(), expected, rtol=1e-10, atol=1e-14)
        assert np.allclose(new.aux[e].numpy(), P - K @ S @ K.T + q**2 * np.eye(4), rtol=1e-10, atol=1e-14)
    assert (torch.linalg.eigvalsh(new.aux) > 0).all()  # the posterior stays a covariance


def test_attention_steps_on_the_entry_of_largest_step_alone() -> None:
    task, state, theta, u_h, u, x_next = arm_step()
    scale = (40.0, 40.0, 1.0, 1.0)
    new = Learner(task, learner_config(task, "attention", {"eta": 0.1, "step_scale": scale})).update(
        Learner(task, learner_config(task, "attention")).init(theta), state, u_h, u, x_next).theta
    for e in range(2):
        r, H = arm_by_hand(state, theta[e].tolist(), u_h[e].tolist(), x_next[e].tolist(), e)
        step = [-0.1 * scale[j] * 2 * sum(r[i] * H[i, j] for i in range(2)) for j in range(4)]
        focus = max(range(4), key=lambda j: abs(step[j]))
        expected = [float(theta[e, j]) + (step[j] if j == focus else 0.0) for j in range(4)]
        assert torch.allclose(new[e], torch.tensor(expected, dtype=f64), rtol=1e-12)
        assert sum(1 for j in range(4) if float(new[e, j]) != float(theta[e, j])) == 1


def test_with_one_theta_entry_attention_is_the_prediction_error_learner() -> None:
    task, state, theta, u_h, u, x_next = lander_step()
    plain = Learner(task, learner_config(task, "prediction-error"))
    focused = Learner(task, learner_config(task, "attention"))
    a = plain.update(plain.init(theta), state, u_h, u, x_next).theta
    assert torch.equal(focused.update(focused.init(theta), state, u_h, u, x_next).theta, a)


@pytest.mark.parametrize(("name", "key", "value", "message"), [
    ("decaying", "tau", 0.0, r"learner.tau must be > 0, got 0.0; fix: --set learner.tau=20.0 \(the default\)"),
    ("forgetting", "forget", 1.0, r"learner.forget must be < 1 \(1 forgets everything every step\), got 1.0"),
    ("forgetting", "forget", -0.1, r"learner.forget must be >= 0, got -0.1"),
    ("huber", "delta", -1.0, r"learner.delta must be > 0, got -1.0"),
    ("kalman", "noise", 0.0, r"learner.noise must be > 0, got 0.0"),
    ("kalman", "process_std", -0.1, r"learner.process_std must be >= 0, got -0.1"),
    ("kalman", "epsilon", 0.1, r"learner.epsilon does not apply to learner 'kalman' \(its settings: learner.eta, learner.noise, "
                               r"learner.prior_std, learner.process_std\); fix: drop learner.epsilon"),
    ("sign", "rule", "likelihood", r"learner.rule does not apply to learner 'sign'"),
])
def test_a_zoo_constant_out_of_range_is_a_usage_error(name: str, key: str, value: object, message: str) -> None:
    task = LunarLander()
    with pytest.raises(UsageError, match=message):
        learner_config(task, name, {key: value}).validate(task)


def test_a_setting_another_family_reads_is_refused_with_this_familys_keys(cli, store) -> None:
    out = cli("simulate", "--learner", "kalman", "--set", "learner.tau=3", "--store", str(store))
    assert out.exit_code == 2
    assert ("unknown setting 'learner.tau' for learner 'kalman'; valid keys: learner.name, learner.eta, learner.noise, learner.prior_std, "
            "learner.process_std") in out.stderr
    assert not (store / "demos").exists()
