"""What an evaluation measures at every step of a rolled-out batch (paper, section 6).

    theta_error        ||theta_t - theta*||      the true learner's internal model error
    effort             ||u_t - uH_t||            how much the robot changed the command
    action_optimality  ||uH_t - u*(x_t)||        u* optimal under the true dynamics and objective
    task_cost          the task part of the robot's cost for step t (from x_{t+1} and u_t)
    reward             r_R(theta_{t+1}, x_{t+1}, u_t, uH_t)
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.rollout import Trajectory
from midle_cli.tasks import Task, TaskState


class StepMetrics(NamedTuple):
    """(E, T) per-step measurements."""

    theta_error: Tensor
    effort: Tensor
    action_optimality: Tensor
    task_cost: Tensor
    reward: Tensor


def step_metrics(task: Task, traj: Trajectory) -> StepMetrics:
    """Measure every step of a trajectory batch."""
    E, T = traj.x.shape[:2]
    flat = lambda v: v.reshape(E * T, *v.shape[2:])  # noqa: E731
    state = TaskState(flat(traj.x), flat(traj.phase), flat(traj.goal))
    next_state = TaskState(flat(traj.x_next), flat(traj.phase), flat(traj.goal))
    u, u_h = flat(traj.u), flat(traj.u_h)
    theta_star = torch.tensor(task.theta_star, dtype=traj.theta.dtype)
    u_star = task.optimal_action(state)
    values = (
        (traj.theta - theta_star).norm(dim=-1),
        (traj.u - traj.u_h).norm(dim=-1),
        (u_h - u_star).norm(dim=-1).reshape(E, T),
        task.task_cost(next_state, u).reshape(E, T),
        task.robot_reward(flat(traj.theta_next), next_state, u, u_h).reshape(E, T),
    )
    return StepMetrics(*values)


class EpisodeSummary(NamedTuple):
    """(E,) per-episode summaries."""

    theta_error_auc: Tensor
    effort_first_quarter: Tensor
    effort_last_quarter: Tensor
    task_cost_total: Tensor
    ret: Tensor
    final_theta_error: Tensor


def episode_summary(m: StepMetrics) -> EpisodeSummary:
    """Areas, totals and quarter means over each episode's steps."""
    T = m.effort.shape[1]
    q = max(1, T // 4)
    return EpisodeSummary(
        m.theta_error.sum(1), m.effort[:, :q].mean(1), m.effort[:, T - q :].mean(1),
        m.task_cost.sum(1), m.reward.sum(1), m.theta_error[:, -1],
    )
