"""Preference influence: its likelihood and learner against hand-computed steps, and what one episode reveals of Q.

The references are scalar: with A = I, B = b I, R = r I and a diagonal Q the human's LQ problem
splits into one problem per axis, whose Riccati equation q = P^2 b^2 / (r + b^2 P) has the
positive root P = (q b^2 + sqrt(q^2 b^4 + 4 b^2 q r)) / (2 b^2), gain K = b P / (r + b^2 P) and
command precision 2 beta (r + b^2 P). Nothing here calls the task's DARE.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from midle_cli.errors import UsageError
from midle_cli.learners import Learner, learner_config
from midle_cli.tasks import TaskState
from midle_cli.tasks.preference_influence import PreferenceInfluence

f64 = torch.float64


def axis_policy(q: np.ndarray, b: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Per axis: the LQ gain K and the Riccati weight S = r + b^2 P for state costs q (closed form)."""
    P = (q * b * b + np.sqrt(q * q * b**4 + 4 * b * b * q * r)) / (2 * b * b)
    return b * P / (r + b * b * P), r + b * b * P


def hand_log_likelihood(q: np.ndarray, e: np.ndarray, u: np.ndarray, task: PreferenceInfluence) -> float:
    """log P(u | e; diag q): a product of one Gaussian per axis, mean -K e and precision 2 beta S."""
    K, S = axis_policy(q, task.B, task.R)
    precision = 2.0 * task.beta * S
    return float(np.sum(0.5 * np.log(precision / (2 * math.pi)) - 0.5 * precision * (u + K * e) ** 2))


def axis_information(q: np.ndarray, e: np.ndarray, task: PreferenceInfluence) -> np.ndarray:
    """Per axis, the Fisher information of q_i in one command at error e: K'(q)^2 e^2 2 beta S + (S'/S)^2 / 2."""
    h = 1e-6  # central differences of the closed forms
    dK = (axis_policy(q + h, task.B, task.R)[0] - axis_policy(q - h, task.B, task.R)[0]) / (2 * h)
    dlogS = (np.log(axis_policy(q + h, task.B, task.R)[1]) - np.log(axis_policy(q - h, task.B, task.R)[1])) / (2 * h)
    _, S = axis_policy(q, task.B, task.R)
    return dK**2 * e**2 * 2 * task.beta * S + 0.5 * dlogS**2


def one_state(task: PreferenceInfluence, x: tuple[float, ...]) -> TaskState:
    return TaskState(torch.tensor([x], dtype=f64), torch.zeros(1, dtype=torch.int64), torch.tensor([task.goals[0]], dtype=f64))


@pytest.mark.parametrize("q", [(1.0, 1.0, 1.0), (1.43, 1.43, 0.14), (0.3, 2.0, 0.7)])
def test_the_likelihood_equals_the_per_axis_gaussian(q: tuple[float, ...]) -> None:
    task = PreferenceInfluence()
    state = one_state(task, (0.25, 0.2, 0.3))
    u = torch.tensor([[0.3, -0.1, -0.2]], dtype=f64)
    got = float(task.log_likelihood(torch.tensor([q], dtype=f64), state, u)[0])
    e = (state.x - state.goal)[0].numpy()
    assert got == pytest.approx(hand_log_likelihood(np.array(q), e, u[0].numpy(), task), rel=1e-9, abs=1e-9)


def test_one_likelihood_step_is_the_hand_gradient_projected_onto_the_trace() -> None:
    task = PreferenceInfluence()
    learner = Learner(task, learner_config(task, "likelihood"))
    state = one_state(task, (0.25, 0.2, 0.3))
    u = torch.tensor([[0.15, -0.12, -0.05]], dtype=f64)
    theta = np.array([1.0, 1.0, 1.0])
    e = (state.x - state.goal)[0].numpy()
    h = 1e-6  # central differences of the hand log-likelihood
    grad = np.array([(hand_log_likelihood(theta + h * d, e, u[0].numpy(), task) - hand_log_likelihood(theta - h * d, e, u[0].numpy(), task))
                     / (2 * h) for d in np.eye(3)])
    step = learner.config.eta * grad
    expected = theta + step - step.mean()  # no bound is active: the projection onto sum = 3 removes the mean
    ls = learner.update(learner.init(torch.tensor(theta[None], dtype=f64)), state, u, u, state.x)
    assert np.allclose(ls.theta[0].numpy(), expected, atol=1e-7)
    assert float(ls.theta.sum()) == pytest.approx(3.0, abs=1e-12) and np.abs(step).max() > 1e-3  # a real step, on the trace


def test_the_projection_keeps_the_trace_and_the_bounds() -> None:
    layout = PreferenceInfluence().layout
    v = torch.tensor([[3.5, 0.2, -1.0], [1.2, 1.1, 1.0], [0.0, 0.0, 0.0]], dtype=f64)
    p = layout.project(v)
    assert torch.allclose(p.sum(-1), torch.full((3,), 3.0, dtype=f64), atol=1e-12)
    assert bool((p >= 0.05 - 1e-12).all() and (p <= 2.0 + 1e-12).all())
    # first row: 3.5 is capped at 2.0 and -1.0 lifted to 0.05, so the free entry takes the rest: 3 - 2.05
    assert torch.allclose(p[0], torch.tensor([2.0, 0.95, 0.05], dtype=f64), atol=1e-9)
    # the projection is the nearest point: no feasible point on a grid of the plane is closer
    grid = torch.stack(torch.meshgrid(torch.linspace(0.05, 2.0, 80, dtype=f64), torch.linspace(0.05, 2.0, 80, dtype=f64), indexing="ij"), -1)
    points = torch.cat([grid.reshape(-1, 2), 3.0 - grid.reshape(-1, 2).sum(-1, keepdim=True)], -1)
    points = points[(points[:, 2] >= 0.05) & (points[:, 2] <= 2.0)]
    for row, proj in zip(v, p):
        assert float((proj - row).norm()) <= float((points - row).norm(dim=-1).min()) + 1e-9


def test_one_passive_episode_pins_diag_q_down_to_a_third_of_the_gap() -> None:
    """Cramer-Rao: the inverse Fisher information of theta_0 from the commands of one Passive episode (trace fixed).

    Per axis the command is N(-K(q) e, 1 / (2 beta S(q))): the information of q_i sums axis_information
    over the episode's steps; the axes are independent.
    """
    task = PreferenceInfluence()
    generator = torch.Generator().manual_seed(0)
    state, _ = task.initial(1, generator, demo=False)
    theta0 = torch.tensor([task.theta_0], dtype=f64)
    q = np.array(task.theta_0)
    info = np.zeros(3)
    for _ in range(task.steps):  # the Passive human keeps theta_0 here: the bound is for estimating theta_0
        info += axis_information(q, (state.x - state.goal)[0].numpy(), task)
        u = task.sample_action(theta0, state, generator)
        state = task.step(state, u)
    # theta lives on the plane sum(theta) = 3: the bound is the inverse information restricted to that plane
    U = np.linalg.qr(np.array([[1.0, -1.0, 0.0], [1.0, 0.0, -1.0]]).T)[0]  # (3, 2) orthonormal basis of the plane
    std = np.sqrt(np.diag(U @ np.linalg.inv(U.T @ np.diag(info) @ U) @ U.T))
    gap = np.abs(np.array(task.theta_star) - q)
    assert np.all(std < gap / 3), f"Cramer-Rao std {std} against a third of the gap {gap / 3}"
    assert np.all(std <= 1.0 / np.sqrt(info) + 1e-12)  # the constraint can only add information


def test_the_closed_form_fisher_matches_the_tasks_own_score() -> None:
    """E[score score'] of the task's log-likelihood (autograd, Monte Carlo) equals the closed-form Fisher information."""
    task = PreferenceInfluence()
    state = one_state(task, (0.3, 0.25, 0.35))
    generator = torch.Generator().manual_seed(1)
    N = 20000
    states = TaskState(*(v.expand(N, *v.shape[1:]).clone() for v in state))
    theta = torch.tensor([task.theta_0], dtype=f64).expand(N, -1).clone().requires_grad_(True)
    u = task.sample_action(theta.detach(), states, generator)
    (score,) = torch.autograd.grad(task.log_likelihood(theta, states, u).sum(), theta)
    mc = (score[:, :, None] * score[:, None, :]).mean(0).numpy()
    closed = axis_information(np.array(task.theta_0), (state.x - state.goal)[0].numpy(), task)
    assert np.allclose(np.diag(mc), closed, rtol=0.05)
    assert np.abs(mc - np.diag(np.diag(mc))).max() < 0.05 * closed.min()  # independent axes: no cross information


def test_the_goal_moves_on_every_reach_and_cycles() -> None:
    task = PreferenceInfluence()
    state, _ = task.initial(2, torch.Generator().manual_seed(0), demo=False)
    goals = []
    for _ in range(task.steps):
        goals.append(state.goal[0].tolist())
        state = task.step(state, torch.zeros(2, 3, dtype=f64))
    reach = task.reach_steps
    assert goals[0] == list(task.goals[0]) and goals[reach - 1] == list(task.goals[0])
    assert goals[reach] == list(task.goals[1]) and goals[2 * reach] == list(task.goals[0]) and len(goals) == 4 * reach


def test_a_theta_star_off_the_trace_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match=r"task.theta_star must have the trace of task.theta_0 \(3: .* summing to 2.1; fix: scale"):
        PreferenceInfluence(theta_star=(1.0, 1.0, 0.1)).validate()


def test_the_bayes_shapes_hold_theta0_and_theta_star_on_the_trace() -> None:
    task = PreferenceInfluence()
    shapes = task.theta_set()
    assert torch.allclose(shapes.sum(-1), torch.full((len(shapes),), 3.0, dtype=f64))
    for target in (task.theta_0, task.theta_star):
        assert float((shapes - torch.tensor(target, dtype=f64)).norm(dim=-1).min()) < 0.01
    assert len(shapes) == len(torch.unique(shapes.round(decimals=6), dim=0)) == 25  # 27 grid points; the three of equal entries are one shape
