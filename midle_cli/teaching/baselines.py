"""The baselines the robot's policies are trained and evaluated as: one record each, in one registry.

A baseline says which task family it serves (teaching: the robot teaches the dynamics; assistance:
the robot assists while the person learns a goal or preference), and either which model of the
human its trained robot reasons with (``human``: a kind of teaching/human.py) or, for the untrained
ones, the robot it runs. The registry's order is the order of tables and figures.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from midle_cli.draws import Draws
from midle_cli.rollout import RandomCorrection, Robot
from midle_cli.tasks import Task
from midle_cli.teaching.human import FITTED, STATIC, TRUE
from midle_cli.teaching.robots import PassiveRobot

TEACHING, ASSISTANCE = "teaching", "assistance"
TEACHING_TASKS = ("lunar-lander", "robot-arm", "linear")
"""Tasks where the robot teaches the human the dynamics; the others are assistance tasks."""
RANDOM_STREAM_OFFSET = 1_000_003
"""Evaluate's Random baseline draws its perturbations from seed + this (a stream apart from the episodes')."""

UntrainedRobot = Callable[[Task, float, Draws], Robot]
"""An untrained baseline's robot from (task, the Random baseline's scale, the draws its perturbations take)."""


@dataclass(frozen=True)
class Baseline:
    """One baseline: the task families it serves and the robot's model of the human (trained) or its robot (untrained)."""

    name: str
    families: tuple[str, ...]
    human: str | None = None
    """The kind of the robot's model of the human a trained baseline reasons with (teaching/human.py); None: untrained."""
    untrained: UntrainedRobot | None = None
    """The robot of an untrained baseline."""

    @property
    def trained(self) -> bool:
        """Whether `midle teach` trains a policy for it."""
        return self.human is not None

    @property
    def reads_f_phi(self) -> bool:
        """Whether its robot reasons with the fitted f_phi (so a Dyna round re-fits f_phi to its rollouts)."""
        return self.human == FITTED

    @property
    def reads_truth(self) -> bool:
        """Whether its robot needs the simulated learner's own rule (so it cannot run on real data or with a live person)."""
        return self.human == TRUE

    def robot(self, task: Task, random_scale: float | None, draws: Draws | torch.Generator) -> Robot:
        """The robot of an untrained baseline (``random_scale`` None: the task's assist_scale)."""
        if self.untrained is None:
            raise ValueError(f"baseline {self.name} runs a trained policy")
        return self.untrained(task, task.assist_scale if random_scale is None else random_scale, Draws.of(draws))


BASELINES: dict[str, Baseline] = {b.name: b for b in (
    Baseline("active-teach", (TEACHING,), FITTED),
    Baseline("learning-assist", (ASSISTANCE,), FITTED),
    Baseline("oracle", (TEACHING, ASSISTANCE), TRUE),
    Baseline("static-assist", (ASSISTANCE,), STATIC),
    Baseline("passive-learn", (TEACHING,), untrained=lambda task, scale, draws: PassiveRobot()),
    Baseline("random", (TEACHING, ASSISTANCE), untrained=RandomCorrection),
)}
"""Every baseline by name, in the order of tables and figures."""
ORDER = tuple(BASELINES)
TRAINED_BASELINES = {f: tuple(b.name for b in BASELINES.values() if b.trained and f in b.families) for f in (TEACHING, ASSISTANCE)}
"""Baselines whose policy `midle teach` trains, by task family."""
UNTRAINED_BASELINES = {f: tuple(b.name for b in BASELINES.values() if not b.trained and f in b.families) for f in (TEACHING, ASSISTANCE)}
"""Baselines evaluate runs without a policy, by task family."""


def task_family(task: str) -> str:
    """'teaching' for the tasks where the robot teaches dynamics, else 'assistance'."""
    return TEACHING if task in TEACHING_TASKS else ASSISTANCE
