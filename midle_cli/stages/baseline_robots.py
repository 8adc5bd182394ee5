"""Each baseline's robot, built from a job spec: what evaluate runs, and what simulate --policy runs the same way.

A trained policy is one of the robot kinds (teaching/robot_kinds.py): a PPO network or a
model-predictive planner, told apart by policy.json's ``policy_type`` alone. Either
reasons with the robot's model of the human its baseline names (teaching/human.py), started at the
episodes' theta_0 where that model may know it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from midle_cli.artifacts import model_io, policy_io
from midle_cli.draws import Draws
from midle_cli.learners import Learner, LearnerConfig
from midle_cli.model.belief import command_filter
from midle_cli.planning import Planner, PlannerSettings, PlanningRobot
from midle_cli.rollout import Robot
from midle_cli.tasks import Task
from midle_cli.teaching.baselines import BASELINES, RANDOM_STREAM_OFFSET, Baseline
from midle_cli.teaching.human import HumanModel, filters, human_model
from midle_cli.teaching.robot_kinds import RobotKind, policy_kind
from midle_cli.teaching.robots import PolicyRobot, deterministic


def _ppo_robot(spec: dict[str, Any], task: Task, human: HumanModel, start: Any) -> Robot:
    network = policy_io.read_network(Path(spec["policy"]), spec["info"])
    return PolicyRobot(task, deterministic(network), human, start)


def _planning_robot(spec: dict[str, Any], task: Task, human: HumanModel, start: Any) -> Robot:
    settings = PlannerSettings(**spec["info"]["mpc"])
    settings = dataclasses.replace(settings, seed=settings.seed + spec["seed"])  # each evaluation seed samples its own plans
    return PlanningRobot(Planner(task, human, settings, spec["alpha"]), start)


def robot_kind(info: dict[str, Any], source: str) -> RobotKind:
    """The kind of the policy a policy.json (its content ``info``) describes."""
    return policy_kind(info.get("policy_type"), source)


def baseline_robot(spec: dict[str, Any], task: Task, theta0: torch.Tensor) -> Robot:
    """The robot of one baseline, as a job spec describes it (its policy.json content and model folder, seed, episodes)."""
    baseline = BASELINES[spec["baseline"]]
    if not baseline.trained:
        return baseline.robot(task, spec["random_scale"], Draws.shared(spec["seed"] + RANDOM_STREAM_OFFSET))
    human = _human(baseline, spec, task)
    build = _ppo_robot if robot_kind(spec["info"], spec["policy"]).network else _planning_robot
    return build(spec, task, human, human.begin(theta0))


def _human(baseline: Baseline, spec: dict[str, Any], task: Task) -> HumanModel:
    """The robot's model of the human its baseline names: f_phi (with the command filter the policy's teach.belief asks for),
    the true learner, or a static theta."""
    info = spec["info"]
    f_phi, belief, learner = None, None, None
    if baseline.reads_f_phi:
        f_phi, meta = model_io.read(Path(spec["model"]))
        belief = command_filter(task, f_phi, meta) if filters(info.get("belief")) else None
    if baseline.reads_truth:
        learner = Learner(task, LearnerConfig.from_json(info["learner"] or spec["learner"]))
    assert baseline.human is not None  # a trained baseline names its model of the human
    return human_model(baseline.human, task, f_phi=f_phi, learner=learner, belief=belief)
