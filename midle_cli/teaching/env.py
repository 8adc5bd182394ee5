"""The teaching MDP as environments for stable-baselines3: a batched VecEnv and a single gymnasium Env.

Both wrap the same TeachingMDP, so there is one copy of the step. Environment i draws its
random numbers from a stream seeded with seed + i: the batched form therefore reproduces a
DummyVecEnv of single environments built with the same seeds. Episodes end after the task's
steps; time is part of the observation, so the end is a termination, not a truncation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from midle_cli.draws import Draws
from midle_cli.tasks import Task
from midle_cli.teaching.human import HumanModel
from midle_cli.teaching.mdp import TeachingMDP, observation_size


def spaces(task: Task) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """Observation and action spaces of the teaching MDP (float32; actions normalised to [-1, 1])."""
    obs = gym.spaces.Box(-np.inf, np.inf, (observation_size(task),), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (task.m,), np.float32)  # corrections in units of task.action_bound
    return obs, act


class TeachingVecEnv(VecEnv):
    """N environments of the teaching MDP stepped by one batched call (f_phi once per step)."""

    def __init__(self, task: Task, human: HumanModel, alpha: float, num_envs: int, seed: int):
        obs_space, act_space = spaces(task)
        self.mdp = TeachingMDP(task, human, alpha, Draws.per_row(range(seed, seed + num_envs)))
        super().__init__(num_envs, obs_space, act_space)
        self._actions: np.ndarray | None = None

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Reseed environment i with seed + i (applies from the next reset)."""
        if seed is None:
            return [None] * self.num_envs
        self.mdp.draws = Draws.per_row(range(seed, seed + self.num_envs))
        return [seed + i for i in range(self.num_envs)]

    def reset(self) -> np.ndarray:
        """Observations (N, obs) of fresh episodes."""
        return self.mdp.reset().numpy().astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the corrections for step_wait."""
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """Step every environment; finished episodes restart at once (SB3 auto-reset)."""
        assert self._actions is not None, "step_async must come first"
        result = self.mdp.step(torch.as_tensor(np.asarray(self._actions), dtype=torch.float64).reshape(self.num_envs, -1))
        effort = result.effort.numpy() if result.effort is not None else np.zeros(self.num_envs)
        infos: list[dict[str, Any]] = [{"effort": float(e)} for e in effort]  # the reward's effort part, for the training curve
        if result.terminal_obs is not None:
            terminal = result.terminal_obs.numpy().astype(np.float32)
            for i, info in enumerate(infos):
                info["terminal_observation"] = terminal[i]
                info["TimeLimit.truncated"] = False
        dones = np.full(self.num_envs, result.done)
        return result.obs.numpy().astype(np.float32), result.reward.numpy().astype(np.float32), dones, infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the shared MDP, once per selected environment (no rendering: render_mode None)."""
        value = None if attr_name == "render_mode" else getattr(self.mdp, attr_name)
        return [value] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the shared MDP."""
        setattr(self.mdp, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: VecEnvIndices = None, **kwargs: Any) -> list[Any]:
        """Call a method of the shared MDP, once per selected environment."""
        return [getattr(self.mdp, method_name)(*args, **kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No environment is wrapped."""
        return [False] * len(list(self._get_indices(indices)))


class TeachingEnv(gym.Env):
    """One environment of the teaching MDP (for SB3's check_env and one-at-a-time stepping)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: Task, human: HumanModel, alpha: float, seed: int):
        self.observation_space, self.action_space = spaces(task)
        self.mdp = TeachingMDP(task, human, alpha, Draws.per_row([seed]))
        self._pending: np.ndarray | None = None  # the episode the MDP started when the last one ended

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode (or hand out the one begun when the last ended)."""
        super().reset(seed=seed)
        if seed is not None:
            self.mdp.draws = Draws.per_row([seed])
            self._pending = None
        obs = self._pending if self._pending is not None else self.mdp.reset().numpy()[0].astype(np.float32)
        self._pending = None
        return obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step; at the end of the episode returns its last observation and terminated=True."""
        result = self.mdp.step(torch.as_tensor(np.asarray(action), dtype=torch.float64).reshape(1, -1))
        obs = result.obs.numpy()[0].astype(np.float32)
        if result.terminal_obs is not None:
            self._pending = obs
            obs = result.terminal_obs.numpy()[0].astype(np.float32)
        effort = float(result.effort[0]) if result.effort is not None else 0.0
        return obs, float(result.reward[0]), result.done, False, {"effort": effort}
