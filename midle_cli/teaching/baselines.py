"""The baselines the robot's policies are trained and evaluated as, by task family."""

from __future__ import annotations

TEACHING_TASKS = ("lunar-lander", "robot-arm", "linear")
"""Tasks where the robot teaches the human the dynamics; the others are assistance tasks."""
TRAINED_BASELINES = {"teaching": ("active-teach", "oracle"), "assistance": ("learning-assist", "oracle", "static-assist")}
"""Baselines whose policy `midle teach` trains, by task family."""
RANDOM_STREAM_OFFSET = 1_000_003
"""Evaluate's Random baseline draws its perturbations from seed + this (a stream apart from the episodes')."""


def task_family(task: str) -> str:
    """'teaching' for the tasks where the robot teaches dynamics, else 'assistance'."""
    return "teaching" if task in TEACHING_TASKS else "assistance"
