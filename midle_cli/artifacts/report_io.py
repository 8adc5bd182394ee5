"""Read and write ``report`` artifacts (schemas/report.schema.json): stats.json and its documents."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema

from midle_cli.artifacts.schemas import load_schema, read_json

STATS, MARKDOWN, HTML = "stats.json", "report.md", "report.html"


def write(folder: Path, stats: dict[str, Any], markdown: str | None, html: str | None) -> None:
    """Check stats against the schema, then write stats.json and the documents given (None: not written)."""
    jsonschema.validate(stats, load_schema("report")["stats_json"])
    (folder / STATS).write_text(json.dumps(stats, indent=2, sort_keys=True, allow_nan=False) + "\n")
    if markdown is not None:
        (folder / MARKDOWN).write_text(markdown, encoding="utf-8")
    if html is not None:
        (folder / HTML).write_text(html, encoding="utf-8")


def read_stats(folder: Path) -> dict[str, Any]:
    """The stats object of a published report."""
    return read_json(folder / STATS, "the report's statistics", "re-run `midle report --force`")


def main_file(folder: Path) -> Path:
    """The report's main document: report.html, else report.md, else stats.json."""
    for name in (HTML, MARKDOWN, STATS):
        if (folder / name).exists():
            return folder / name
    return folder
