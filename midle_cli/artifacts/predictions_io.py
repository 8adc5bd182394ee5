"""Read and write ``predictions`` artifacts (schemas/predictions.schema.json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.artifacts.evaluation_io import schema_table
from midle_cli.artifacts.schemas import load_schema
from midle_cli.errors import ArtifactError, InvalidInputError


class PredictionsData(NamedTuple):
    """A predictions artifact in memory: the per-frame table and info.json."""

    frames: pa.Table
    info: dict[str, Any]


def write(folder: Path, columns: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
    """Write predictions.parquet (every required column; theta where given) and info.json; returns a summary."""
    schema = load_schema("predictions")
    spec = [c for c in schema["columns"] if c["name"] in columns or not c.get("optional")]
    table = schema_table(columns, spec, "predictions lack columns")
    pq.write_table(table, folder / schema["files"]["predictions"])
    (folder / schema["files"]["info"]).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    summary = {"frames": table.num_rows, "episodes": info["episodes"], "mean_loglik": info["mean_loglik"], "theta_error": info["theta_error"]}
    if "worse_than_constant" in info:  # episodes that fit worse than a human who does not learn
        summary.update(constant_mean_loglik=info["constant_mean_loglik"], worse_than_constant=len(info["worse_than_constant"]))
    if "trust" in info:  # whether theta^ on these demos can be trusted, and the first fix
        summary.update(trusted=info["trust"]["trusted"], trust=info["trust"]["verdict"])
    return summary


def read(folder: Path) -> PredictionsData:
    """Read a predictions folder; raise InvalidInputError naming every missing required column."""
    schema = load_schema("predictions")
    files = schema["files"]
    try:
        frames = pq.read_table(folder / files["predictions"])
        info = json.loads((folder / files["info"]).read_text())
    except (OSError, json.JSONDecodeError, pa.ArrowException) as exc:
        raise ArtifactError(f"{folder}: cannot read the predictions ({exc}); re-run `midle predict` with --force") from None
    missing = [c["name"] for c in schema["columns"] if not c.get("optional") and c["name"] not in frames.column_names]
    if missing:
        raise InvalidInputError(f"{folder / files['predictions']} lacks columns {missing}; re-run `midle predict` with --force")
    return PredictionsData(frames, info)
