"""Read and write ``policy`` artifacts: the trained network and policy.json, which describes it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from midle_cli.artifacts.policy_curve import write_curve
from midle_cli.errors import ArtifactError

if TYPE_CHECKING:
    from stable_baselines3 import PPO

POLICY, INFO = "policy.zip", "policy.json"


def write(folder: Path, ppo: PPO | None, info: dict[str, Any], curve: dict[str, list[Any]] | None = None) -> None:
    """Write the network (POLICY) and its training curve (none for a planner, which stores its settings in INFO alone), then INFO."""
    if ppo is not None:
        ppo.save(folder / POLICY)
    if curve is not None:
        write_curve(folder, curve)
    (folder / INFO).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")


def read_info(folder: Path) -> dict[str, Any]:
    """The content of policy.json; an unreadable file is an ArtifactError naming it."""
    try:
        info: dict[str, Any] = json.loads((folder / INFO).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{folder / INFO}: cannot read the policy description ({exc}); re-run `midle teach` with --force") from None
    return info


def read(folder: Path) -> tuple[PPO, dict[str, Any]]:
    """A published policy and its policy.json; a file that fails to load is an ArtifactError."""
    from stable_baselines3 import PPO

    try:
        info = json.loads((folder / INFO).read_text())
        ppo = PPO.load(folder / POLICY, device="cpu")
    except Exception as exc:  # noqa: BLE001 - SB3 raises many kinds for a broken zip
        reason = f"{type(exc).__name__}: {exc}"
        raise ArtifactError(f"{folder / POLICY}: cannot load the policy ({reason}); re-run `midle teach` with --force") from None
    return ppo, info
