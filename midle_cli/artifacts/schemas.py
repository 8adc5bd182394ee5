"""Access to the JSON descriptions of every artifact in ``schemas/``.

The folder sits at the top of the repository; a wheel carries a copy inside the package
(``midle_cli/_schemas``). Code and tests read the same files.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

_PACKAGE = Path(__file__).resolve().parents[1]


def schema_dir() -> Path:
    """The folder holding the schema files."""
    for candidate in (_PACKAGE / "_schemas", _PACKAGE.parent / "schemas"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("schemas/ not found next to the midle_cli package; reinstall midle-cli")


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The parsed ``schemas/<name>.schema.json``."""
    with open(schema_dir() / f"{name}.schema.json", encoding="utf-8") as fh:
        schema: dict[str, Any] = json.load(fh)
    return schema
