"""Read and write ``paper`` artifacts (schemas/paper.schema.json): claims.json, paper.md and the copied figures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jsonschema

from midle_cli.artifacts.schemas import load_schema

CLAIMS, MARKDOWN, FIGURES = "claims.json", "paper.md", "figures"


def write(folder: Path, claims: dict[str, Any], markdown: str, figures: list[tuple[Path, str]]) -> None:
    """Check claims against the schema, then write claims.json, paper.md and each figure (source file, name under figures/)."""
    jsonschema.validate(claims, load_schema("paper")["claims_json"])
    (folder / CLAIMS).write_text(json.dumps(claims, indent=2, sort_keys=True, allow_nan=False) + "\n")
    (folder / MARKDOWN).write_text(markdown, encoding="utf-8")
    if figures:
        (folder / FIGURES).mkdir()
    for source, name in figures:
        shutil.copyfile(source, folder / FIGURES / name)
