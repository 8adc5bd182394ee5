"""The robot's planning problem: an MDP whose state holds the human's internal model (paper, section 5).

State s = (x, theta) plus the human's current command uH and the time left; action a, the
robot's correction (uR = uH + a, executed u = uH + alpha a), given to the policy as a / bound
in [-1, 1]. One step:

    x'     = f(x, u)                           (the task's linear physics)
    theta' = the human model's update          (teaching/human.py: f_phi for Active Teach / Learning Assist,
                                               Dyna-style, an ensemble's member drawn per episode; the true
                                               learner for the Oracle; theta itself for Static Assist)
    r      = r_R(theta', x', u, uH)            (the task's robot reward)
    uH'    ~ P(. | x'; theta')                 (the LQ Boltzmann human under theta')

Every environment of the batch steps in lockstep (all episodes have the task's length), so
the human model is called once per step for all of them.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.tasks import Task, TaskState
from midle_cli.teaching.human import HumanModel


def observation(task: Task, state: TaskState, theta: Tensor, u_h: Tensor, t: int) -> Tensor:
    """What the robot's policy sees: (x - goal, theta, uH, fraction of the episode done), (E, n + d + m + 1)."""
    done = torch.full((state.x.shape[0], 1), t / task.steps, dtype=state.x.dtype)
    return torch.cat([state.x - state.goal, theta, u_h, done], dim=-1)


def observation_size(task: Task) -> int:
    """Length of one observation vector."""
    return task.n + task.layout.dim + task.m + 1


class StepResult(NamedTuple):
    """One step of the batch."""

    obs: Tensor  # (N, obs) after the step (the reset observation where an episode ended)
    reward: Tensor  # (N,)
    done: bool  # every episode ends at the same step
    terminal_obs: Tensor | None  # (N, obs) the last observation of the finished episodes
    effort: Tensor | None = None  # (N,) ||u - uH||^2, the effort part of the reward (every task's r_R subtracts it)


class TeachingMDP:
    """A batch of N environments of the robot's MDP, stepped together."""

    def __init__(self, task: Task, human: HumanModel, alpha: float, draws: Draws):
        self.task, self.human, self.alpha, self.draws = task, human, alpha, draws
        self.num_envs = len(draws.generators)
        self.t = 0

    def reset(self) -> Tensor:
        """Start new episodes in every environment: observations (N, obs)."""
        state, theta0 = self.task.initial(self.num_envs, self.draws, demo=False)
        self.state = state
        with torch.no_grad():
            self.s = self.human.begin(theta0, self.draws)
        self.theta = self.human.theta(self.s)
        self.t = 0
        self.u_h = self.human.act(self.s, self.state, self.draws)
        return observation(self.task, self.state, self.theta, self.u_h, self.t)

    def step(self, action: Tensor) -> StepResult:
        """Apply normalised corrections (N, m) in [-1, 1] (times task.action_bound); returns the next step."""
        task = self.task
        a = task.action_bound * action.to(torch.float64).clamp(-1.0, 1.0)
        u_h, state = self.u_h, self.state
        u = u_h + self.alpha * a
        next_state = task.advance(state, task.next_state(state, u))
        with torch.no_grad():
            self.s = self.human.update(self.s, state, u_h, u, next_state)
        self.theta = self.human.theta(self.s)
        # scored at x' against the goal of the step taken, as evaluate scores it (goals on a clock move on after the step)
        reward = task.robot_reward(self.theta, TaskState(next_state.x, state.phase, state.goal), u, u_h)
        self.state, self.t = next_state, self.t + 1
        self.u_h = self.human.act(self.s, next_state, self.draws)
        obs = observation(task, next_state, self.theta, self.u_h, self.t)
        effort = (u - u_h).square().sum(-1)
        if self.t < task.steps:
            return StepResult(obs, reward, False, None, effort)
        return StepResult(self.reset(), reward, True, obs, effort)
