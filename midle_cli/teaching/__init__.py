"""The robot's side: the teaching MDP, its environments, and the robots the baselines run."""

from midle_cli.teaching.env import TeachingEnv, TeachingVecEnv
from midle_cli.teaching.mdp import MODES, TeachingMDP, observation, observation_size

__all__ = ["MODES", "TeachingEnv", "TeachingMDP", "TeachingVecEnv", "observation", "observation_size"]
