"""The task as artifacts record it: one typed record with one JSON form, the lookup of an artifact's task, and its identity.

Every artifact that depends on a task writes ``TaskRecord.of(task).to_json()`` (demos: the
``midle`` block of meta/info.json; model: model.json; policy: policy.json; evaluation:
info.json) and every reader rebuilds the task through ``TaskRecord.from_json(...).build()``,
so a new task constant, or a task from a file, changes this module alone.

A task's identity is its constants, not its name (every task file is task ``linear``): the
sizes, the dynamics, the human's costs, rationality and learning constants, theta's layout,
bounds and truth, the goals and the step (``identity``); not what only shapes an episode or a
robot (its length, starts, the human's first belief, the demos' robot, the robot's bound, names
shown in reports: ``EPISODE``). ``digest`` hashes the identity; it is computed from the task
record an artifact already holds, so artifacts of any age are compared and no id changed.
Where inputs meet (predict, teach, simulate --policy, evaluate, fit --init-from, pooled demos)
``check_same_task`` refuses a mismatch (exit 3) naming the first constant that differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from midle_cli.artifacts.manifest import canonical_json
from midle_cli.coercion import build_task
from midle_cli.errors import ArtifactError, InvalidInputError, UsageError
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
        return build_task(self.name, {**self.constants, **(overrides or {})})


EPISODE = frozenset({
    "steps", "theta_0", "B_0", "x0", "x0_low", "x0_high", "start", "start_spread", "assist_scale", "action_bound",
    "label", "state_names", "state_units", "command_names", "command_units",
})
"""Constants that shape an episode or a robot, not the task: stages may set them apart (as may every ``demo_*`` constant)."""
SHAPE = ("name", "n", "m", "theta names", "theta low", "theta high", "theta simplex")
"""The part of the identity a model's network is built for (what ``fit --init-from`` needs to be the same)."""
LABELS = {"n": "state size n", "m": "command size m", "name": "task"}


def identity(task: Task) -> dict[str, Any]:
    """The constants that make a task what it is, as plain JSON values: sizes, theta's layout, then every other constant."""
    layout = task.layout
    constants = {k: v for k, v in dataclasses.asdict(task).items() if k not in EPISODE and not k.startswith("demo_")}
    found = {"name": task.name, "n": task.n, "m": task.m, **constants, "theta names": list(layout.names), "theta low": list(layout.low),
             "theta high": list(layout.high), "theta simplex": layout.simplex, "theta*": list(task.theta_star)}
    plain: dict[str, Any] = json.loads(json.dumps(found))  # tuples as lists, as a recorded task reads back
    return plain


def digest(task: Task) -> str:
    """The task's identity as 16 hex digits: equal for tasks that differ in episode constants alone."""
    return hashlib.sha256(canonical_json(identity(task)).encode()).hexdigest()[:16]


def _as_task(task: Task | TaskRecord, source: str) -> Task:
    """A built task; a recorded task that no longer builds is an ArtifactError naming ``source``."""
    if isinstance(task, Task):
        return task
    try:
        return task.build()
    except UsageError as exc:
        raise ArtifactError(f"{source}: its recorded task does not build ({exc}); fix: re-run the stage that made it with --force") from None


def first_difference(ours: Mapping[str, Any], theirs: Mapping[str, Any], keys: tuple[str, ...] | None = None) -> str | None:
    """The first key (of ``keys``, else of either mapping) whose values differ, or None."""
    order = keys if keys is not None else tuple(dict.fromkeys([*ours, *theirs]))
    return next((k for k in order if ours.get(k) != theirs.get(k)), None)


def check_same_task(task: Task, recorded: Task | TaskRecord, source: str, *, shape_only: bool = False, fix: str = "") -> None:
    """Refuse an input made for another task: an InvalidInputError (exit 3) naming the first constant that differs.

    Args:
        task: this run's task (its input's, changed by --task-file, --set task.* or a config).
        recorded: the task the input records (a record from any version: built, so absent constants take their defaults).
        source: the input, for the message (e.g. "model 3f9a...").
        shape_only: compare only what a model's network is built for (SHAPE): sizes and theta's layout.
        fix: the fix to suggest; by default, inputs of one task or dropping the setting that changes it.
    """
    ours, theirs = identity(task), identity(_as_task(recorded, source))
    key = first_difference(ours, theirs, SHAPE if shape_only else None)
    if key is None:
        return
    what = LABELS.get(key) or (key if key in SHAPE or key == "theta*" else f"task.{key}")
    fix = fix or (f"give {source.split()[0]} artifacts made for this task (`midle show` prints each one's task), or drop the "
                  f"--task-file or setting that makes {what} differ")
    raise InvalidInputError(f"{source} was made for another task: its {what} is {_shown(theirs.get(key))}, this run's is "
                            f"{_shown(ours.get(key))} (task digests {digest(_as_task(recorded, source))} and {digest(task)}); "
                            f"fix: {fix}")


def _shown(value: Any, limit: int = 60) -> str:
    """A constant as one line of JSON (which escapes every control character), cut at ``limit``."""
    text = json.dumps(value, ensure_ascii=True)
    return text if len(text) <= limit else text[:limit] + "..."
