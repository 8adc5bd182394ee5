"""The robots the baselines run at evaluation time, against the true simulated learner.

A trained policy acts on the same observation as in its MDP, with theta replaced by what the
robot can know: its model of the human's estimate from the observed history (teaching/human.py:
f_phi for Active Teach and Learning Assist, the truth for the Oracle, the prior theta_0 for Static
Assist). Passive Learn never intervenes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from midle_cli.rollout import OpenLoop
from midle_cli.tasks import Task, TaskState
from midle_cli.teaching.human import HumanModel, Tracking
from midle_cli.teaching.mdp import observation

PolicyFn = Callable[[np.ndarray], np.ndarray]  # observations (E, obs) float32 -> corrections (E, m)


def deterministic(network: Any) -> PolicyFn:
    """A PPO network's mean action, as ``network.predict(obs, deterministic=True)`` returns it, without predict's per-call
    mode switch and input checks, which cost a served step more than the network itself."""
    if getattr(network, "squash_output", False):
        return lambda obs: network.predict(obs, deterministic=True)[0]
    network.set_training_mode(False)
    space = network.action_space

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = network._predict(torch.as_tensor(obs, device=network.device), deterministic=True)
        return np.clip(a.cpu().numpy().reshape((-1, *space.shape)), space.low, space.high)

    return act


class PolicyRobot(Tracking):
    """A trained policy acting on (x - goal, its model's estimate of theta, uH, time)."""

    def __init__(self, task: Task, policy: PolicyFn, human: HumanModel, start: Any):
        self.task, self.policy, self.human, self.s = task, policy, human, start
        self._belief: Tensor | None = None

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        self.s = self.human.sync(self.s, theta)  # only the Oracle's model reads the true theta
        self._belief = self.human.theta(self.s)
        obs = observation(self.task, state, self._belief, u_h, t).numpy().astype(np.float32)
        a = torch.as_tensor(self.policy(obs), dtype=torch.float64).reshape(u_h.shape)
        return self.task.action_bound * a.clamp(-1.0, 1.0)  # policies act in units of the bound


class PassiveRobot(OpenLoop):
    """Passive Learn: uR = uH, no intervention."""

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        return torch.zeros_like(u_h)
