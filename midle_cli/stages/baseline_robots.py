"""Each baseline's robot, built from a job spec: what evaluate runs, and what simulate --policy runs the same way."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from midle_cli.artifacts import model_io, policy_io
from midle_cli.draws import Draws
from midle_cli.learners import Learner, LearnerConfig
from midle_cli.model import FPhi
from midle_cli.model.belief import CommandFilter, command_filter
from midle_cli.planning import FittedLearning, Planner, PlannerSettings, PlanningRobot, StaticLearning, TrueLearning
from midle_cli.planning.mpc import LearningModel
from midle_cli.rollout import RandomCorrection, Robot
from midle_cli.tasks import Task
from midle_cli.teaching.baselines import RANDOM_STREAM_OFFSET
from midle_cli.teaching.robots import ModelTracker, PassiveRobot, PolicyRobot, PriorTracker, TruthTracker


def baseline_robot(spec: dict[str, Any], task: Task, theta0: torch.Tensor) -> Robot:
    """The robot of one baseline, as a job spec describes it (its policy and model folders, seed, episodes)."""
    baseline, E = spec["baseline"], spec["episodes"] * len(spec["seeds"])
    if baseline == "passive-learn":
        return PassiveRobot()
    if baseline == "random":
        scale = task.assist_scale if spec["random_scale"] is None else spec["random_scale"]
        return RandomCorrection(task, scale, Draws.shared(spec["seed"] + RANDOM_STREAM_OFFSET))
    if policy_io.read_info(Path(spec["policy"])).get("planner") == "mpc":
        return _planning_robot(spec, task, theta0)
    network, _ = policy_io.read(Path(spec["policy"]))
    policy = lambda obs: network.predict(obs, deterministic=True)[0]  # noqa: E731
    if baseline in ("active-teach", "learning-assist"):
        model, meta = model_io.read(Path(spec["model"]))
        return PolicyRobot(task, policy, ModelTracker(model, E, _belief(spec, task, model, meta)))
    if baseline == "oracle":
        return PolicyRobot(task, policy, TruthTracker())
    return PolicyRobot(task, policy, PriorTracker(theta0))


def _belief(spec: dict[str, Any], task: Task, model: FPhi, meta: dict[str, Any]) -> CommandFilter | None:
    """The command filter the policy's teach.belief asks for (policies made before the setting filter, as its default does)."""
    if policy_io.read_info(Path(spec["policy"])).get("belief", "filter") != "filter":
        return None
    return command_filter(task, model, meta)


def _planning_robot(spec: dict[str, Any], task: Task, theta0: torch.Tensor) -> PlanningRobot:
    """The model-predictive robot a planner policy describes, planning through its human model."""
    info = policy_io.read_info(Path(spec["policy"]))
    settings = PlannerSettings(**info["mpc"])
    settings = dataclasses.replace(settings, seed=settings.seed + spec["seed"])  # each evaluation seed samples its own plans
    model: LearningModel
    start: Any  # the model's own state: a learner's, f_phi's, or theta itself
    if info["mode"] == "true":
        truth = TrueLearning(task, Learner(task, LearnerConfig.from_json(info["learner"] or spec["learner"])))
        model, start = truth, truth.learner.init(theta0)
    elif info["mode"] == "model":
        f_phi, meta = model_io.read(Path(spec["model"]))
        fitted = FittedLearning(task, f_phi, _belief(spec, task, f_phi, meta))
        model, start = fitted, fitted.begin(theta0.shape[0])
    else:
        model, start = StaticLearning(task), theta0
    return PlanningRobot(Planner(task, model, settings, spec["alpha"]), start, true_theta=info["mode"] == "true")
