"""The task as artifacts record it: one typed record with one JSON form, and the lookup of an artifact's task.

Every artifact that depends on a task writes ``TaskRecord.of(task).to_json()`` (demos: the
``midle`` block of meta/info.json; model: model.json; policy: policy.json; evaluation:
info.json) and every reader rebuilds the task through ``TaskRecord.from_json(...).build()``,
so a new task constant, or a task from a file, changes this module alone.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from midle_cli.errors import ArtifactError
from midle_cli.tasks import Task

SIZES = ("n", "m")
"""Keys of the JSON form that the task derives (state and command sizes), not constants."""


@dataclass(frozen=True)
class TaskRecord:
    """A task by name and constants, with the sizes it implies (n states, m commands)."""

    name: str
    """The task's name (lunar-lander, robot-arm, goal-influence, preference-influence)."""
    constants: Mapping[str, Any]
    """Every constant of the task, by field name, as plain JSON values."""
    n: int | None = None
    """State dimension (None in a record read from JSON without it)."""
    m: int | None = None
    """Command dimension (None in a record read from JSON without it)."""

    @classmethod
    def of(cls, task: Task) -> TaskRecord:
        """The record of a built task."""
        return cls(task.name, dataclasses.asdict(task), task.n, task.m)

    def settings(self) -> dict[str, Any]:
        """The task section of a resolved config: name and constants, without the sizes (they follow from the name)."""
        return {"name": self.name, **self.constants}

    def to_json(self) -> dict[str, Any]:
        """The JSON form: name first, then the constants, then n and m (the order meta/info.json keeps)."""
        sizes = {k: v for k, v in (("n", self.n), ("m", self.m)) if v is not None}
        return {"name": self.name, **self.constants, **sizes}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str) -> TaskRecord:
        """A record from its JSON form; one without a string 'name' is an ArtifactError naming ``source``."""
        name = data.get("name") if isinstance(data, Mapping) else None
        if not isinstance(name, str):
            raise ArtifactError(f"{source}: the recorded task has no name (expected a 'name' string, got {name!r}); "
                                "fix: re-run the stage that made it with --force")
        constants = {k: v for k, v in data.items() if k != "name" and k not in SIZES}
        return cls(name, constants, data.get("n"), data.get("m"))

    def build(self, overrides: Mapping[str, Any] | None = None) -> Task:
        """The task with its recorded constants, then ``overrides`` applied; both checked like any setting."""
        from midle_cli.settings import build_task  # here, not above: the settings engine imports this record

        return build_task(self.name, {**self.constants, **(overrides or {})})


def task_of(kind: str, folder: Path) -> TaskRecord:
    """The task recorded in an artifact of ``kind`` at ``folder`` (demos, model, policy or evaluation)."""
    from midle_cli.artifacts import demos, evaluation_io, model_io, policy_io

    if kind == "demos":
        block = demos.read_info(folder)["midle"].get("task")
    elif kind == "model":
        block = model_io.read_meta(folder).get("task")
    elif kind == "policy":
        block = policy_io.read_info(folder).get("task")
    elif kind == "evaluation":
        block = evaluation_io.read_info(folder).get("task")
    else:
        raise ArtifactError(f"{folder}: a {kind} artifact records no task; expected demos, model, policy or evaluation")
    return TaskRecord.from_json(block or {}, f"{kind} {folder.name}")
