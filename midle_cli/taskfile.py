"""Task files: a lab's own robot as a TOML file of the linear task's constants (``--task-file robot.toml``).

The file holds ``task.*`` keys of the ``linear`` task at its top level (or inside a ``[task]``
table), e.g. ``A = [[1.0, 0.0], [0.0, 1.0]]``, ``theta = ["B[0,0]"]``; every key it leaves out
keeps the linear task's default (the robot arm's constants). The constants become the task of
the stage, so they are recorded in every artifact and hashed into its id like any setting.
`midle task identify` writes one from demos.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from midle_cli.coercion import build_task
from midle_cli.errors import UsageError
from midle_cli.tasks import Task
from midle_cli.tasks.linear import LinearTask
from midle_cli.toml_file import load_toml

NAME = LinearTask.name


def load(path: Path) -> dict[str, Any]:
    """The task constants of a task file (unchecked values; the settings layer checks them).

    Read as config files are: a FIFO is refused unopened, and tables nested thousands deep or an integer
    of over 4300 digits are a usage error, not an internal one.
    """
    data = load_toml(path, "task file", f"midle task identify --demos REF --out {path}, or write one (docs/your-robot.md)")
    if set(data) == {"task"} and isinstance(data["task"], dict):
        data = data["task"]
    if data.get("name", NAME) != NAME:
        raise UsageError(f"task file {path}: name must be '{NAME}' (the task a file defines), got {data['name']!r}; "
                         "fix: give the robot's name as label = \"...\"")
    return {k: v for k, v in data.items() if k != "name"}


def file_task(stage: str, stage_cfg: Any, path: Path, named: Mapping[str, Any], values: Mapping[str, Any]) -> tuple[Any, Task]:
    """A stage's settings and task when the task comes from a task file (its constants < config < env < --set)."""
    if named.get(f"{stage}.task") not in (None, NAME):
        raise UsageError(f"--task {named[f'{stage}.task']} and --task-file {path} both name the task; fix: give one of them")
    if hasattr(stage_cfg, "task"):
        stage_cfg = dataclasses.replace(stage_cfg, task=NAME)
    try:
        return stage_cfg, build_task(NAME, {**load(path), **values})
    except UsageError as exc:
        raise UsageError(str(exc) if str(exc).startswith("task file") else f"task file {path}: {exc}") from None


def render(task: LinearTask, notes: list[str]) -> str:
    """A task file holding every constant of ``task``, with ``notes`` as comments at the top."""
    lines = [f"# {note}" for note in notes]
    lines += [f"name = \"{NAME}\""]
    for field in dataclasses.fields(task):
        lines.append(f"{field.name} = {_toml(getattr(task, field.name))}")
    return "\n".join(lines) + "\n"


def _toml(value: Any) -> str:
    """A constant as a TOML value (tuples as arrays; JSON's strings and numbers are TOML's)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return json.dumps(value)
