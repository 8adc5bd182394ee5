"""Read and write ``policy`` artifacts: tensors and JSON, never a pickle, so reading a policy cannot run code.

A policy folder holds ``policy.json`` (what the policy is and everything needed to rebuild it)
and, for a trained network, ``policy.pt`` (its state dict: tensors only, read with
``weights_only=True``). ``policy.json["policy_type"]`` says which:

- ``sb3-actor-critic``: a stable-baselines3 ``ActorCriticPolicy``; ``network`` records its
  observation and action spaces, ``net_arch``, activation and the other constructor settings,
  and the policy is rebuilt from them and given the tensors of ``policy.pt``.
- any other type (a planner such as MPC) stores its settings in ``policy.json`` alone; this
  module reads them and leaves the rebuilding to the code of that type.

Policies of the first format (stable-baselines3's ``policy.zip``, whose loader unpickles) are
refused: re-run `midle teach`.
"""

from __future__ import annotations

import json
import math
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from midle_cli.errors import ArtifactError

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.policies import ActorCriticPolicy

INFO, WEIGHTS, LEGACY = "policy.json", "policy.pt", "policy.zip"
SB3 = "sb3-actor-critic"
FORMAT_VERSION = 3  # 2 also held mode and planner, which policy_type and the baseline say; 1 was policy.zip
ACTIVATIONS = ("Tanh", "ReLU", "ELU", "LeakyReLU", "GELU", "SiLU")


def _space(box: Any) -> dict[str, Any]:
    """A Box space as JSON: shape, dtype and bounds (null for an infinite bound)."""
    return {"shape": list(box.shape), "dtype": str(box.dtype),
            "low": [None if math.isinf(v) else float(v) for v in box.low.reshape(-1)],
            "high": [None if math.isinf(v) else float(v) for v in box.high.reshape(-1)]}


def _box(spec: dict[str, Any]) -> Any:
    import gymnasium as gym
    import numpy as np

    shape = tuple(int(d) for d in spec["shape"])
    low = np.array([-np.inf if v is None else v for v in spec["low"]], dtype=spec["dtype"]).reshape(shape)
    high = np.array([np.inf if v is None else v for v in spec["high"]], dtype=spec["dtype"]).reshape(shape)
    return gym.spaces.Box(low, high, shape, np.dtype(spec["dtype"]))


def network_of(ppo: PPO) -> dict[str, Any]:
    """Everything needed to rebuild a PPO model's actor-critic network, as JSON."""
    policy = ppo.policy
    activation = policy.activation_fn.__name__
    if activation not in ACTIVATIONS or type(policy).__name__ != "ActorCriticPolicy":
        raise ValueError(f"cannot describe a {type(policy).__name__} with {activation} as JSON")
    return {"class": "ActorCriticPolicy", "observation_space": _space(policy.observation_space),
            "action_space": _space(policy.action_space), "net_arch": policy.net_arch, "activation_fn": activation,
            "ortho_init": policy.ortho_init, "log_std_init": policy.log_std_init, "share_features_extractor": policy.share_features_extractor}


def write(folder: Path, ppo: PPO, info: dict[str, Any]) -> None:
    """Write the network's tensors (policy.pt) and policy.json: ``info`` plus the policy type and how to rebuild it."""
    import torch

    state = {k: v.detach().cpu().contiguous() for k, v in ppo.policy.state_dict().items()}
    torch.save(state, folder / WEIGHTS)
    write_info(folder, {**info, "policy_type": SB3, "network": network_of(ppo)})


def write_info(folder: Path, info: dict[str, Any]) -> None:
    """Write policy.json (sorted keys); a planner's policy is this file alone, with its own ``policy_type``."""
    if not isinstance(info.get("policy_type"), str):
        raise ValueError("policy.json needs a policy_type")
    (folder / INFO).write_text(json.dumps({**info, "format_version": FORMAT_VERSION}, indent=2, sort_keys=True) + "\n")


def read_info(folder: Path) -> dict[str, Any]:
    """The content of policy.json; an unreadable file, or a policy of the first format, is an ArtifactError naming it."""
    if (folder / LEGACY).exists():
        raise ArtifactError(f"{folder / LEGACY}: a policy in the first format (a stable-baselines3 zip, which loading would "
                            "unpickle) is not read; fix: re-run `midle teach` (with --force) to store it as tensors and JSON")
    path = folder / INFO
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        reason = type(exc).__name__ if isinstance(exc, RecursionError) else str(exc)[:200]
        raise ArtifactError(f"{path}: cannot read the policy description ({reason}); re-run `midle teach` with --force") from None
    if not isinstance(info, dict) or not isinstance(info.get("policy_type"), str):
        raise ArtifactError(f"{path}: not a policy description (no policy_type); fix: re-run `midle teach` with --force")
    return info


def read(folder: Path) -> tuple[ActorCriticPolicy, dict[str, Any]]:
    """The policy network rebuilt from policy.json and given the tensors of policy.pt (in eval mode, on the CPU)."""
    info = read_info(folder)
    return read_network(folder, info), info


def read_network(folder: Path, info: dict[str, Any]) -> ActorCriticPolicy:
    """The policy network of a policy whose policy.json (already read: ``info``) describes it, given the tensors of policy.pt."""
    if info["policy_type"] != SB3:
        raise ArtifactError(f"{folder / INFO}: policy_type '{info['policy_type']}' has no network to load; "
                            f"fix: read it with the code of that policy type")
    try:
        policy = _rebuild(info["network"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ArtifactError(f"{folder / INFO}: the network description is not usable ({type(exc).__name__}: {exc}); "
                            "re-run `midle teach` with --force") from None
    policy.load_state_dict(load_tensors(folder / WEIGHTS))
    policy.set_training_mode(False)
    return policy


def _rebuild(network: dict[str, Any]) -> ActorCriticPolicy:
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    if network["class"] != "ActorCriticPolicy" or network["activation_fn"] not in ACTIVATIONS:
        raise ValueError(f"unknown network class {network['class']!r} or activation {network['activation_fn']!r}")
    return ActorCriticPolicy(
        _box(network["observation_space"]), _box(network["action_space"]), lambda _: 0.0, net_arch=network["net_arch"],
        activation_fn=getattr(torch.nn, network["activation_fn"]), ortho_init=bool(network["ortho_init"]),
        log_std_init=float(network["log_std_init"]), share_features_extractor=bool(network["share_features_extractor"]),
    )


def load_tensors(path: Path) -> dict[str, Any]:
    """A state dict saved by torch.save, read with ``weights_only=True``: tensors only, anything else refused."""
    state, why = _read_tensors(path)
    if state is None:
        raise ArtifactError(f"{path}: {why}; nothing in it was run; re-run the stage that wrote it with --force")
    return state


def tensor_problem(path: Path) -> str | None:
    """Why a file is not a dict of named tensors as the loaders read it (``weights_only=True``), or None; nothing in it runs."""
    return _read_tensors(path)[1] or None


def _read_tensors(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(the state dict, "") or (None, why it is not one)."""
    import torch

    try:
        with warnings.catch_warnings():  # torch warns about a foreign file's pickle protocol before refusing it
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        reason = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        return None, f"not a file of tensors ({type(exc).__name__}: {reason})"
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        return None, f"holds {type(state).__name__}, not a dict of named tensors"
    return state, ""
