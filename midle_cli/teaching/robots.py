"""The robots the baselines run at evaluation time, against the true simulated learner.

A trained policy acts on the same observation as in its MDP, with theta replaced by what the
robot can know: f_phi's online estimate from the observed history (Active Teach, Learning
Assist), the truth (Oracle) or the prior theta_0 (Static Assist). Passive Learn never
intervenes; Random perturbs the human's command.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from midle_cli.model import FPhi
from midle_cli.model.belief import Belief, CommandFilter
from midle_cli.tasks import Task, TaskState
from midle_cli.teaching.mdp import observation

PolicyFn = Callable[[np.ndarray], np.ndarray]  # observations (E, obs) float32 -> corrections (E, m)


class ModelTracker:
    """theta^_t from f_phi, fed the observed (x, uH, x') step by step (key/value cache).

    With a ``CommandFilter`` (a model fitted with a start per episode) each step's command also
    corrects the estimate (model/belief.py).
    """

    def __init__(self, model: FPhi, episodes: int, belief: CommandFilter | None = None):
        self.model, self.belief = model.eval(), belief
        self.cov: Tensor | None = None  # the filter's covariance of theta^_t, where there is a filter
        if belief is not None:
            self.theta, self.cov, self.cache = belief.begin(episodes)
        else:
            with torch.no_grad():
                self.theta, self.cache = model.begin(episodes)

    def current(self, theta: Tensor) -> Tensor:
        """The estimate the robot acts on (the true theta is ignored)."""
        return self.theta

    def observe(self, state: TaskState, u_h: Tensor, next_state: TaskState) -> None:
        """Feed one observed step."""
        if self.belief is not None and self.cov is not None:
            self.theta, self.cov, self.cache = self.belief.observe(Belief(self.theta, self.cov, self.cache), state, u_h, next_state)
            return
        with torch.no_grad():
            features = self.model.features(state.x, u_h, next_state.x, state.goal)
            self.theta, self.cache = self.model.advance(self.cache, features)


class TruthTracker:
    """The Oracle reads the human's true theta."""

    def current(self, theta: Tensor) -> Tensor:
        return theta

    def observe(self, state: TaskState, u_h: Tensor, next_state: TaskState) -> None:
        return None


class PriorTracker:
    """Static Assist believes the human keeps theta_0 for ever."""

    def __init__(self, theta0: Tensor):
        self.theta0 = theta0

    def current(self, theta: Tensor) -> Tensor:
        return self.theta0

    def observe(self, state: TaskState, u_h: Tensor, next_state: TaskState) -> None:
        return None


Tracker = ModelTracker | TruthTracker | PriorTracker


class PolicyRobot:
    """A trained policy acting on (x - goal, its belief about theta, uH, time)."""

    def __init__(self, task: Task, policy: PolicyFn, tracker: Tracker):
        self.task, self.policy, self.tracker = task, policy, tracker
        self._belief: Tensor | None = None

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        self._belief = self.tracker.current(theta)
        obs = observation(self.task, state, self._belief, u_h, t).numpy().astype(np.float32)
        a = torch.as_tensor(self.policy(obs), dtype=torch.float64).reshape(u_h.shape)
        return self.task.action_bound * a.clamp(-1.0, 1.0)  # policies act in units of the bound

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        self.tracker.observe(state, u_h, next_state)

    def belief(self) -> Tensor | None:
        return self._belief


class PassiveRobot:
    """Passive Learn: uR = uH, no intervention."""

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        return torch.zeros_like(u_h)

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        return None

    def belief(self) -> Tensor | None:
        return None
