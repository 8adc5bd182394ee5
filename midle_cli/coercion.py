"""Settings values coerced to their fields' types and applied to a dataclass; a task built from its constants.

Below both the settings engine (layers, files, environment) and the recorded task (``TaskRecord.build``),
so both read and check values one way.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Mapping
from typing import Any

from midle_cli.errors import UsageError
from midle_cli.setting_tables import split_tables
from midle_cli.tasks import Task, task_class

EXPECTED = {bool: "true or false", int: "an integer", str: "a string"}
"""The types a value is taken as it is, and how a message names them."""


def coerce(key: str, value: Any, typ: Any) -> Any:
    """Convert a JSON/TOML value to the annotated type of ``key``, or raise a UsageError."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(typ)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return coerce(key, value, option)
            except UsageError as exc:
                errors.append(str(exc))
        raise UsageError(errors[0])
    if origin is tuple:
        args = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise UsageError(f"{key}: expected a list, got {show_value(value)}")
        inner = args[0]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(key, v, inner) for v in value)
        if len(args) != len(value):
            raise UsageError(f"{key}: expected a list of {len(args)} values, got {len(value)}")
        return tuple(coerce(key, v, t) for v, t in zip(value, args))
    if typ in EXPECTED:  # taken as it is: a bool is not an integer here, though Python counts it as one
        if isinstance(value, typ) and (typ is bool or not isinstance(value, bool)):
            return value
        raise UsageError(f"{key}: expected {EXPECTED[typ]}, got {show_value(value)}")
    if typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise UsageError(f"{key}: expected a finite number, got {show_value(value)}")
            return float(value)
        raise UsageError(f"{key}: expected a number, got {show_value(value)}")
    raise TypeError(f"{key}: settings of type {typ} are not supported")


def show_value(value: Any) -> str:
    """A setting's value as JSON for a message; values JSON has no form for (a TOML date) as their text."""
    return json.dumps(value, default=str)


def apply(section: str, obj: Any, values: Mapping[str, Any]) -> Any:
    """A copy of the dataclass ``obj`` with ``{field: value}`` applied (``field.key`` or a table for a settings field such as teach.mpc)."""
    hints = typing.get_type_hints(type(obj))
    types_ = {f.name: hints[f.name] for f in dataclasses.fields(obj)}
    flat, nested = split_tables(section, values, types_)
    unknown = sorted(set(flat) - set(types_))
    if unknown:
        raise UsageError(f"unknown setting '{section}.{unknown[0]}'; valid keys: " + ", ".join(f"{section}.{k}" for k in types_))
    changes = {k: coerce(f"{section}.{k}", v, types_[k]) for k, v in flat.items()}
    changes.update({name: apply(f"{section}.{name}", getattr(obj, name), table) for name, table in nested.items()})
    return dataclasses.replace(obj, **changes)


def build_task(name: str, values: Mapping[str, Any]) -> Task:
    """The task ``name`` with ``{constant: value}`` applied and validated."""
    if values.get("name", name) != name:
        raise UsageError(f"task.name '{values['name']}' conflicts with the chosen task '{name}'; give one of them")
    task = apply("task", task_class(name)(), {k: v for k, v in values.items() if k != "name"})
    task.validate()
    return task
