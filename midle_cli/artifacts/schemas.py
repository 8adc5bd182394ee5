"""Access to the JSON descriptions of every artifact in ``schemas/``.

The folder sits at the top of the repository; a wheel carries a copy inside the package
(``midle_cli/_schemas``). Code and tests read the same files.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

from midle_cli.errors import ArtifactError

_PACKAGE = Path(__file__).resolve().parents[1]


def schema_dir() -> Path:
    """The folder holding the schema files."""
    for candidate in (_PACKAGE / "_schemas", _PACKAGE.parent / "schemas"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("schemas/ not found next to the midle_cli package; reinstall midle-cli")


def read_json(path: Path, what: str, fix: str) -> dict[str, Any]:
    """The object in the JSON file ``path``; unreadable, an ArtifactError naming it, what it holds and the fix."""
    try:
        content: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: cannot read {what} ({exc}); {fix}") from None
    return content


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The parsed ``schemas/<name>.schema.json``."""
    with open(schema_dir() / f"{name}.schema.json", encoding="utf-8") as fh:
        schema: dict[str, Any] = json.load(fh)
    return schema


@cache
def validator(name: str) -> Any:
    """A validator of ``schemas/<name>.schema.json``, built once: checking the schema itself costs more than checking a manifest."""
    schema = load_schema(name)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def validate(instance: Any, name: str) -> None:
    """Raise jsonschema's most relevant ValidationError when ``instance`` does not follow the schema ``name``."""
    error = jsonschema.exceptions.best_match(validator(name).iter_errors(instance))
    if error is not None:
        raise error
