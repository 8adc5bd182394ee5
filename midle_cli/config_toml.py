"""Resolved settings written back as a TOML file that ``--config`` reads."""

from __future__ import annotations

import json
from typing import Any


def render_toml(values: dict[str, Any], notes: dict[str, dict[str, str]] | None = None) -> str:
    """Resolved settings as a TOML file that ``--config`` reads back (unset values commented, ``notes`` as end-of-line comments)."""
    lines: list[str] = []
    for section, table in values.items():
        lines.append(f"[{section}]")
        for key, value in table.items():
            if (key == "name" and section == "task") or isinstance(value, dict):
                continue
            text = json.dumps(_plain(value))
            note = (notes or {}).get(section, {}).get(key)
            line = f"# {key} = (unset: default)" if value is None else f"{key} = {text}"
            lines.append(f"{line}  # {note}" if note else line)
        lines.append("")
        lines += [render_toml({f"{section}.{key}": value}, notes) for key, value in table.items() if isinstance(value, dict)]  # [teach.mpc]
    return "\n".join(lines)


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value
