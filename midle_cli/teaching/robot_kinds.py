"""The kinds of trained robot: a PPO network or a model-predictive planner, one record each.

``teach.planner`` names the kind a policy is made as; its policy.json records the kind as
``policy_type`` alone. What the rest of the code needs to know of a kind is on its record.
"""

from __future__ import annotations

from dataclasses import dataclass

from midle_cli.errors import ArtifactError, one_of


@dataclass(frozen=True)
class RobotKind:
    """One kind of trained robot: how `midle teach` makes it, and how evaluate runs it."""

    planner: str
    """Its name as teach.planner gives it."""
    policy_type: str
    """policy.json's policy_type."""
    network: bool
    """teach trains a network (stored as tensors) rather than storing its settings alone."""
    batches_seeds: bool
    """evaluate runs every seed's episodes in one batch (a planner's cost is per call far more than per episode)."""


ROBOT_KINDS: dict[str, RobotKind] = {k.planner: k for k in (
    RobotKind("ppo", "sb3-actor-critic", network=True, batches_seeds=False),
    RobotKind("mpc", "mpc", network=False, batches_seeds=True),
)}
"""The robot kinds by teach.planner (ppo: the paper's; mpc: plan every step through the robot's model of the human)."""


def planner_kind(planner: str) -> RobotKind:
    """The kind teach.planner names; an unknown name is a UsageError listing the kinds."""
    one_of("teach.planner", planner, tuple(ROBOT_KINDS), "--planner ppo")
    return ROBOT_KINDS[planner]


def policy_kind(policy_type: object, source: str) -> RobotKind:
    """The kind of a policy whose policy.json gives ``policy_type``; an unknown one is an ArtifactError naming ``source``."""
    for kind in ROBOT_KINDS.values():
        if kind.policy_type == policy_type:
            return kind
    known = ", ".join(k.policy_type for k in ROBOT_KINDS.values())
    raise ArtifactError(f"{source}: policy_type {policy_type!r} is none of {known}; fix: re-run `midle teach` with --force")
