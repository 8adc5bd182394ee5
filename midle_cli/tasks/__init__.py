"""The tasks of the paper, and the linear task of a task file, by name."""

from __future__ import annotations

from midle_cli.errors import UsageError
from midle_cli.tasks.base import HumanModel, Task, TaskState, ThetaLayout
from midle_cli.tasks.goal_influence import GoalInfluence
from midle_cli.tasks.linear import LinearTask
from midle_cli.tasks.lunar_lander import LunarLander
from midle_cli.tasks.preference_influence import PreferenceInfluence
from midle_cli.tasks.robot_arm import RobotArm

TASKS: dict[str, type[Task]] = {
    cls.name: cls for cls in (LunarLander, RobotArm, GoalInfluence, PreferenceInfluence, LinearTask)
}
DEFAULT_TASK = LunarLander.name


def task_class(name: str) -> type[Task]:
    """The task class registered under ``name``; a usage error lists the valid names."""
    try:
        return TASKS[name]
    except KeyError:
        raise UsageError(f"unknown task '{name}'; valid tasks: {', '.join(TASKS)}") from None


__all__ = ["DEFAULT_TASK", "TASKS", "HumanModel", "Task", "TaskState", "ThetaLayout", "task_class"]
