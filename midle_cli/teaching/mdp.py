"""The robot's planning problem: an MDP whose state holds the human's internal model (paper, section 5).

State s = (x, theta) plus the human's current command uH and the time left; action a, the
robot's correction (uR = uH + a, executed u = uH + alpha a), given to the policy as a / bound
in [-1, 1]. One step:

    x'     = f(x, u)                           (the task's linear physics)
    theta' = f_phi(history)    mode "model"    (Active Teach / Learning Assist, Dyna-style; with an
                                               ensemble, one member drawn per episode runs it)
           = f_L(theta, ...)   mode "true"     (Oracle: the true learner)
           = theta             mode "static"   (Static Assist: the human never changes)
    r      = r_R(theta', x', u, uH)            (the task's robot reward)
    uH'    ~ P(. | x'; theta')                 (the LQ Boltzmann human under theta')

Every environment of the batch steps in lockstep (all episodes have the task's length), so
f_phi is called once per step for all of them and keeps its key/value cache.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.learners import Learner, LearnerConfig, LearnerState
from midle_cli.model import FPhi, KVCache, ModelEnsemble
from midle_cli.tasks import Task, TaskState

MODES = ("model", "true", "static")


def observation(task: Task, state: TaskState, theta: Tensor, u_h: Tensor, t: int) -> Tensor:
    """What the robot's policy sees: (x - goal, theta, uH, fraction of the episode done), (E, n + d + m + 1)."""
    done = torch.full((state.x.shape[0], 1), t / task.steps, dtype=state.x.dtype)
    return torch.cat([state.x - state.goal, theta, u_h, done], dim=-1)


def observation_size(task: Task) -> int:
    """Length of one observation vector."""
    return task.n + task.layout.dim + task.m + 1


def draw_members(draws: Draws, rows: int, k: int) -> Tensor:
    """The ensemble member that runs each new episode (rows,), uniform over the K members, from the episodes' own streams."""
    return (draws.uniform(rows, 1)[:, 0] * k).long().clamp_max(k - 1)


class StepResult(NamedTuple):
    """One step of the batch."""

    obs: Tensor  # (N, obs) after the step (the reset observation where an episode ended)
    reward: Tensor  # (N,)
    done: bool  # every episode ends at the same step
    terminal_obs: Tensor | None  # (N, obs) the last observation of the finished episodes
    effort: Tensor | None = None  # (N,) ||u - uH||^2, the effort part of the reward (every task's r_R subtracts it)


class TeachingMDP:
    """A batch of N environments of the robot's MDP, stepped together."""

    def __init__(
        self, task: Task, mode: str, alpha: float, draws: Draws,
        model: FPhi | None = None, learner: LearnerConfig | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "model" and model is None:
            raise ValueError("mode 'model' needs the fitted learning-dynamics model")
        if mode == "true" and learner is None:
            raise ValueError("mode 'true' needs the true learner's settings")
        self.task, self.mode, self.alpha, self.draws = task, mode, alpha, draws
        self.model = model.eval() if model is not None else None
        self.learner = Learner(task, learner) if learner is not None else None
        self.num_envs = len(draws.generators)
        self.t = 0

    def reset(self) -> Tensor:
        """Start new episodes in every environment: observations (N, obs)."""
        N = self.num_envs
        state, theta0 = self.task.initial(N, self.draws, demo=False)
        self.state = state
        self.ls: LearnerState | None = None
        self.cache: KVCache | None = None
        self.caches: list[KVCache | None] = []
        if self.mode == "model":
            assert self.model is not None
            with torch.no_grad():
                if isinstance(self.model, ModelEnsemble):
                    self.member = draw_members(self.draws, N, self.model.size)
                    theta, self.caches = self.model.begin_members(self.member)
                else:
                    theta, self.cache = self.model.begin(N)
        elif self.mode == "true":
            assert self.learner is not None
            self.ls = self.learner.init(theta0)
            theta = self.ls.theta
        else:
            theta = theta0
        self.theta = theta
        self.t = 0
        self.u_h = self._human(self.state)
        return observation(self.task, self.state, self.theta, self.u_h, self.t)

    def _human(self, state: TaskState) -> Tensor:
        if self.ls is not None and self.learner is not None:
            return self.learner.act(self.ls, state, self.draws)
        return self.task.sample_action(self.theta, state, self.draws)

    def step(self, action: Tensor) -> StepResult:
        """Apply normalised corrections (N, m) in [-1, 1] (times task.action_bound); returns the next step."""
        task = self.task
        a = task.action_bound * action.to(torch.float64).clamp(-1.0, 1.0)
        u_h, state = self.u_h, self.state
        u = u_h + self.alpha * a
        next_state = task.advance(state, task.next_state(state, u))
        self.theta = self._next_theta(state, u_h, u, next_state)
        # scored at x' against the goal of the step taken, as evaluate scores it (goals on a clock move on after the step)
        reward = task.robot_reward(self.theta, TaskState(next_state.x, state.phase, state.goal), u, u_h)
        self.state, self.t = next_state, self.t + 1
        self.u_h = self._human(next_state)
        obs = observation(task, next_state, self.theta, self.u_h, self.t)
        effort = (u - u_h).square().sum(-1)
        if self.t < task.steps:
            return StepResult(obs, reward, False, None, effort)
        return StepResult(self.reset(), reward, True, obs, effort)

    def _next_theta(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Tensor:
        if self.mode == "model":
            assert self.model is not None
            with torch.no_grad():
                features = self.model.features(state.x, u_h, next_state.x, state.goal)
                if isinstance(self.model, ModelEnsemble):
                    theta, self.caches = self.model.advance_members(self.member, self.caches, features)
                else:
                    assert self.cache is not None
                    theta, self.cache = self.model.advance(self.cache, features)
            return theta
        if self.mode == "true":
            assert self.learner is not None and self.ls is not None
            self.ls = self.learner.update(self.ls, state, u_h, u, next_state.x)
            return self.ls.theta
        return self.theta
