"""The settings tables of docs/configuration.md: every key, its default, where it is declared, its source and its doc.

Read from the code, never typed: the stage config dataclasses (midle_cli/config.py, with a
settings table such as ``teach.mpc`` as a nested dataclass), every task's dataclass and the
learner's, their defaults, the source of each default (midle_cli/provenance.py, what
`midle config show` prints beside a value) and each field's attribute docstring (the string
under it in the class body; a field a subclass restates without one takes its base's). A field
added to any of them appears after `make readme-tables`, and `--check` fails until then.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
from collections.abc import Callable, Mapping
from typing import Any

from midle_cli import provenance
from midle_cli.config import STAGE_CONFIGS
from midle_cli.learners import LearnerConfig, learner_config
from midle_cli.tasks import TASKS

Source = Callable[[str, str], str | None]
"""(section, key) -> where the default comes from (paper, authors' later code, our choice), or None."""


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring on one line}`` of a dataclass, the nearest class in its MRO that documents the field winning."""
    docs: dict[str, str] = {}
    for klass in cls.__mro__:
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0]
        assert isinstance(body, ast.ClassDef)
        for node, after in zip(body.body, body.body[1:]):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr) \
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
                docs.setdefault(node.target.id, " ".join(after.value.value.split()))
    return docs


def shown(value: Any) -> str:
    """A default as `midle config show` writes it in TOML (JSON values), in a code span; None is 'unset'."""
    if value is None:
        return "unset"
    plain = json.dumps(list(value) if isinstance(value, tuple) else value, default=list)
    return f"`{plain}`"


def cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    return text.replace("|", "\\|")


def section_rows(section: str, obj: Any, source: Source, declared: str | None = None) -> list[str]:
    """One row per field of the dataclass instance ``obj`` under ``section``; a nested settings dataclass adds its own rows after."""
    docs = field_docs(type(obj))
    rows, nested = [], []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            nested.append((f"{section}.{f.name}", value))
            continue
        owner = next(k.__name__ for k in type(obj).__mro__ if f.name in getattr(k, "__annotations__", {}))
        rows.append("| " + " | ".join([f"`{section}.{f.name}`", cell(shown(value)), f"`{declared or owner}`",
                                        source(section, f.name) or "—", cell(docs.get(f.name, "—"))]) + " |")
    for name, value in nested:
        rows += section_rows(name, value, source)
    return rows


HEADER = ["| key | default | declared in | default from | what it is |", "| --- | --- | --- | --- | --- |"]


def stage_table(configs: Mapping[str, type] | None = None) -> list[str]:
    """Every stage's settings (``simulate.*`` ... ``report.*``, ``teach.mpc.*``), in the order of the config classes (STAGE_CONFIGS')."""
    out = list(HEADER)
    for stage, cls in (STAGE_CONFIGS if configs is None else configs).items():
        out += section_rows(stage, cls(), lambda section, key: provenance.source(section, key))
    return out


def task_tables() -> list[str]:
    """One table per task: its constants (``task.*``) with that task's defaults and their sources."""
    out: list[str] = []
    for name, cls in TASKS.items():
        out += [f"**`{name}`** (`{cls.__module__}`; default learner `{cls().default_learner}`)", "", *HEADER]
        out += section_rows("task", cls(), lambda section, key, task=name: provenance.source(section, key, task=task))
        out.append("")
    return out[:-1]


def learner_table() -> list[str]:
    """The learner's keys (``learner.*``), then each task's constants per learner it allows (what a demo's learner starts from)."""
    out = section_rows("learner", LearnerConfig(), lambda section, key: provenance.source(section, key))
    keys = [f.name for f in dataclasses.fields(LearnerConfig) if f.name != "name"]
    out = [*HEADER, *out, "", "| task | learner (rule from) | " + " | ".join(f"`learner.{k}`" for k in keys) + " |",
           "| --- " * (len(keys) + 2) + "|"]
    for name, cls in TASKS.items():
        task = cls()
        for learner in task.learners:
            config = learner_config(task, learner)
            rule = provenance.source("learner", "name", learner=learner) or "—"
            default = ", the default" if learner == task.default_learner else ""
            out.append("| " + " | ".join([f"`{name}`", f"`{learner}`{default} ({rule})",
                                           *(cell(shown(getattr(config, k))) for k in keys)]) + " |")
    return out


def tables() -> dict[str, list[str]]:
    """The settings tables by marker name."""
    return {"settings-stages": stage_table(), "settings-tasks": task_tables(), "settings-learners": learner_table()}
