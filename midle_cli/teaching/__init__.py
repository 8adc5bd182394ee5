"""The robot's side: its model of the human, the teaching MDP, its environments, and the robots the baselines run.

The environments subclass SB3's ``VecEnv`` and gymnasium's ``Env``, which take seconds to import,
so they load on first use: evaluating or planning a study never pays for them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from midle_cli.teaching.human import HUMANS, HumanModel, human_model
from midle_cli.teaching.mdp import TeachingMDP, observation, observation_size

if TYPE_CHECKING:
    from midle_cli.teaching.env import TeachingEnv, TeachingVecEnv

__all__ = ["HUMANS", "HumanModel", "TeachingEnv", "TeachingMDP", "TeachingVecEnv", "human_model", "observation", "observation_size"]


def __getattr__(name: str) -> Any:
    """TeachingEnv and TeachingVecEnv, imported when first asked for."""
    if name in ("TeachingEnv", "TeachingVecEnv"):
        from midle_cli.teaching import env

        return getattr(env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
