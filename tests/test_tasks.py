"""Task dynamics, goals and theta layouts against closed forms."""

from __future__ import annotations

import pytest
import torch

from midle_cli.errors import UsageError
from midle_cli.tasks import TASKS, TaskState, ThetaLayout, task_class
from midle_cli.tasks.robot_arm import RobotArm

f64 = torch.float64


@pytest.mark.parametrize("name", list(TASKS))
def test_every_task_is_consistent(name: str) -> None:
    task = TASKS[name]()
    task.validate()
    g = torch.Generator().manual_seed(0)
    for demo in (True, False):
        state, theta = task.initial(7, g, demo=demo)
        assert state.x.shape == (7, task.n) and theta.shape == (7, task.layout.dim)
        assert torch.allclose(task.layout.project(theta), theta, rtol=0, atol=1e-12), "initial thetas lie inside the bounds"
        u = task.sample_action(theta, state, g)
        assert u.shape == (7, task.m)
        assert task.log_likelihood(theta, state, u).shape == (7,)
        assert task.step(state, u).x.shape == state.x.shape
        assert task.robot_reward(theta, state, u, u).shape == (7,)
        assert task.default_learner in task.learners


def test_robot_arm_bias_opposes_motion_towards_the_goal() -> None:
    task = RobotArm()  # bias-x: w* = (-0.15, 0, 0)
    goal = task.goals()[0]
    x = torch.stack([goal + torch.tensor([0.1, 0.0, 0.0], dtype=f64), goal - torch.tensor([0.1, 0.0, 0.0], dtype=f64)])
    state = TaskState(x, torch.zeros(2, dtype=torch.int64), goal.expand(2, -1))
    moved = task.step(state, torch.zeros(2, 3, dtype=f64)).x - x
    # With no command the arm drifts away from the goal by B* w* along x: x' = x + B*(0 - sign(e) w*).
    assert torch.allclose(moved[:, 0], torch.tensor([0.4 * 0.15, -0.4 * 0.15], dtype=f64))
    assert torch.allclose(moved[:, 1:], torch.zeros(2, 2, dtype=f64))


def test_robot_arm_conditions_put_the_bias_on_their_axis() -> None:
    assert RobotArm(condition="bias-x").theta_star == (0.4, 0.4, -0.15, 0.0)
    assert RobotArm(condition="bias-y").theta_star == (0.4, 0.4, 0.0, -0.15)
    with pytest.raises(UsageError, match="task.condition must be one of 'bias-x', 'bias-y', got 'bias-z'"):
        RobotArm(condition="bias-z").validate()


def test_robot_arm_goals_trace_a_counter_clockwise_diamond() -> None:
    g = RobotArm().goals()[:, :2] - torch.tensor(RobotArm().centre[:2], dtype=f64)
    angles = torch.atan2(g[:, 1], g[:, 0])
    assert torch.allclose(torch.diff(angles) % (2 * torch.pi), torch.full((3,), torch.pi / 2, dtype=f64))
    task = RobotArm()
    state = TaskState(task.goals()[[0]] + 0.01, torch.zeros(1, dtype=torch.int64), task.goals()[[0]])
    assert int(task.step(state, task.optimal_action(state)).phase) == 1, "a reached goal hands over to the next"
    assert int(task.step(state, torch.zeros(1, 3, dtype=f64)).phase) == 0, "uncompensated, the bias pushes it away"


def test_optimal_action_of_the_true_arm_cancels_the_bias() -> None:
    task = RobotArm()
    offset = torch.tensor([[0.1, 0.05, 0.0]], dtype=f64)
    state = TaskState(task.goals()[[0]] + offset, torch.zeros(1, dtype=torch.int64), task.goals()[[0]])
    u = task.optimal_action(state)
    # u* = sign(e) w* - K* e, and the executed step then follows the bias-free LQR: x' - g = (I - B* K*) e.
    e_next = task.step(state, u).x - task.goals()[0]
    e = state.x - task.goals()[0]
    assert torch.all(e_next.abs() < e.abs() + 1e-12)


def test_simplex_projection_against_brute_force() -> None:
    layout = ThetaLayout(("b1", "b2"), (0.0, 0.0), (1.0, 1.0), simplex=True)
    g = torch.Generator().manual_seed(0)
    theta = 1.5 * torch.randn(200, 2, generator=g, dtype=f64)
    proj = layout.project(theta)
    full = torch.cat([proj, 1 - proj.sum(-1, keepdim=True)], -1)
    assert (full >= -1e-12).all() and torch.allclose(full.sum(-1), torch.ones(200, dtype=f64))
    # brute force: the nearest point of a fine grid on the simplex is no closer than the projection
    axis = torch.linspace(0, 1, 201, dtype=f64)
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    grid = grid[grid.sum(-1) <= 1]
    v = torch.cat([theta, 1 - theta.sum(-1, keepdim=True)], -1)
    grid3 = torch.cat([grid, 1 - grid.sum(-1, keepdim=True)], -1)
    best = (v[:, None] - grid3[None]).norm(dim=-1).min(1).values
    assert ((v - full).norm(dim=-1) <= best + 1e-9).all()


def test_unknown_task_lists_the_valid_ones() -> None:
    valid = "lunar-lander, robot-arm, goal-influence, preference-influence"
    with pytest.raises(UsageError, match=f"unknown task 'lander'; valid tasks: {valid}"):
        task_class("lander")


def test_theta_outside_bounds_is_rejected() -> None:
    with pytest.raises(UsageError, match=r"task.theta_0 \[2.0\] is outside the theta bounds for B_omega"):
        TASKS["lunar-lander"](B_0=(0.0, 2.0)).validate()
