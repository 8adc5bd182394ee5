"""Settings tables inside a section: ``teach.mpc.horizon`` and ``[teach.mpc]`` name a field of a settings dataclass."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

from midle_cli.errors import UsageError


def split_tables(section: str, values: Mapping[str, Any], types: dict[str, Any]) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Split ``{key: value}`` of a section into its plain fields and ``{table field: {key: value}}``.

    Args:
        section: the section's dotted name, for messages (``teach``).
        values: the section's values; a table field takes ``field.key`` entries or one dict (a TOML table).
        types: the section dataclass's ``{field: annotated type}``.
    """
    flat: dict[str, Any] = {}
    tables: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        head, dot, rest = key.partition(".")
        if not dataclasses.is_dataclass(types.get(head)):
            flat[key] = value
        elif not dot and not isinstance(value, dict):
            shown = json.dumps(value, default=str)
            raise UsageError(f"{section}.{head}: expected a table of settings ({section}.{head}.KEY), got {shown}")
        else:
            tables.setdefault(head, {}).update({rest: value} if dot else value)
    return flat, tables
