"""The robot a live session runs: built from the policy artifact and its model exactly as `midle evaluate` builds it.

``LivePolicy`` is the served policy, checked once when the server starts; ``robot`` is the one place
that builds a session's robot (through ``stages.baseline_robots.baseline_robot``, as evaluate and
``simulate --policy`` do), and ``belief_std`` the one place that reads the spread of the robot's
belief. A live person has no known true theta, so a policy whose robot reads it (an oracle) is
refused.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from midle_cli.artifacts import Artifact, Store, policy_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import UsageError
from midle_cli.rollout import Robot
from midle_cli.tasks import Task
from midle_cli.teaching.baselines import BASELINES
from midle_cli.teaching.robot_kinds import policy_kind


@dataclass(frozen=True)
class LivePolicy:
    """A policy artifact a server runs for people: its description, task, model folder and shared-control weight."""

    artifact: Artifact
    info: dict[str, Any]  # policy.json
    task: Task
    model: Path | None  # the model folder of a policy that plans or tracks through f_phi

    @property
    def alpha(self) -> float:
        """The shared-control weight the robot was trained with: u = uH + alpha a."""
        return float(self.info.get("alpha", 0.5))

    @property
    def planner(self) -> str:
        """The robot kind as teach.planner names it (ppo or mpc)."""
        return policy_kind(self.info.get("policy_type"), f"policy {self.artifact.id}").planner


def load_policy(store: Store, ref: str | None) -> LivePolicy:
    """The policy ``ref`` names (verified), or a UsageError when its robot needs the person's true theta."""
    art = store.load("policy", ref)
    info = policy_io.read_info(art.path)
    baseline = BASELINES[info["baseline"]]
    if baseline.reads_truth:
        kind = policy_kind(info.get("policy_type"), f"policy {art.id}").planner
        raise UsageError(f"policy {art.id} ({info.get('baseline')}, {kind}) is an oracle: its robot reads the "
                         "person's true theta, which a live person does not give; fix: serve an active-teach, learning-assist or "
                         "static-assist policy (`midle teach --baseline active-teach`, with --planner mpc or ppo)")
    task = TaskRecord.from_json(info.get("task") or {}, f"policy {art.id}").build()
    model = store.load("model", info["model"]).path if baseline.reads_f_phi else None
    return LivePolicy(art, info, task, model)


SERVE_WARM_ITERATIONS = 2
"""Iterations of a served planner's warm-started steps where its policy set none (``midle serve --warm-iterations``), searched
between steps (teach.mpc.ahead). On the arm (4 seeds of 10 episodes, the live_auc benchmark's store) Active Teach's AUC in
evaluate was 1.08x today's planner's with 1, 1.04x with 2 and 1.04x with 3 (24.1, 23.2 and 23.0 against 22.2; Passive
Learn 24.8); two (about 90 ms of CPU on an idle core) leave room in a gap of task.dt for the filter's update. Those people are
prediction-error learners, a rule the model's form (gradient-step) contains. Against huber learners, outside it, the same
policies gave 1.08x with 2, 1.07x with 3, and 1.06x with 1 iteration not searched ahead (29.8, 29.4, 29.2 against 27.5;
Passive Learn 30.5): there the served planner keeps a quarter of the full planner's gain over Passive Learn."""


def serving(policy: LivePolicy, warm_iterations: int | None) -> LivePolicy:
    """The policy as served: a planner runs ``warm_iterations`` per warm-started step (None: its own teach.mpc.warm_iterations,
    else SERVE_WARM_ITERATIONS; 0: its settings as they are, as evaluate runs them), searched between steps (teach.mpc.ahead),
    so that a step waits only for the choice between that plan and the shifted one; a PPO policy is unchanged."""
    mpc = policy.info.get("mpc")
    if policy.planner != "mpc" or not isinstance(mpc, dict) or warm_iterations == 0:
        return policy
    count = warm_iterations or mpc.get("warm_iterations") or SERVE_WARM_ITERATIONS
    ahead = bool(mpc.get("warm_start", True))  # a plan that starts afresh each step would run all its iterations in every gap
    return dataclasses.replace(policy, info={**policy.info, "mpc": {**mpc, "warm_iterations": count, "ahead": ahead}})


def robot(policy: LivePolicy, theta0: Tensor, seed: int) -> Robot:
    """A fresh robot for one person: the policy's baseline robot for one episode, its random draws seeded by ``seed``."""
    from midle_cli.stages.baseline_robots import baseline_robot

    spec = {"baseline": policy.info["baseline"], "episodes": 1, "seeds": [seed], "seed": seed, "random_scale": None,
            "policy": str(policy.artifact.path), "info": policy.info, "model": str(policy.model) if policy.model else None,
            "learner": policy.info.get("learner"), "alpha": policy.alpha}
    return baseline_robot(spec, policy.task, theta0)


def belief_std(robot: Robot) -> Tensor | None:
    """The standard deviation (1, d) of the robot's belief where it keeps a covariance (the command filter's), else None."""
    cov = getattr(getattr(robot, "s", None), "cov", None)  # the state of the robot's model of the human (teaching/human.py)
    if not isinstance(cov, torch.Tensor):
        return None
    return torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0.0).sqrt().to(torch.float64)
