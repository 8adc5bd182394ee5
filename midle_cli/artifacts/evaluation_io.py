"""Read and write ``evaluation`` artifacts (schemas/evaluation.schema.json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.artifacts.schemas import load_schema, read_json
from midle_cli.errors import ArtifactError, InvalidInputError


class EvaluationData(NamedTuple):
    """An evaluation in memory: long step table, per-episode summaries, and info.json."""

    steps: pa.Table
    episodes: pa.Table
    info: dict[str, Any]


def _files() -> dict[str, str]:
    files: dict[str, str] = load_schema("evaluation")["files"]
    return files


def _column(values: Any, dtype: str) -> pa.Array:
    if dtype == "list<float64>":
        arr = np.asarray(values, dtype=np.float64)  # (N, d)
        offsets = pa.array(np.arange(0, arr.size + 1, max(arr.shape[1], 1)), pa.int32())
        return pa.ListArray.from_arrays(offsets, pa.array(arr.reshape(-1)))
    return pa.array(values, type={"string": pa.string(), "int64": pa.int64(), "float64": pa.float64()}[dtype])


def schema_table(columns: dict[str, Any], spec: list[dict[str, str]], what: str) -> pa.Table:
    """A table of the columns ``spec`` names, in their schema dtypes; missing ones are a ValueError ``WHAT [names]``."""
    missing = [c["name"] for c in spec if c["name"] not in columns]
    if missing:
        raise ValueError(f"{what} {missing}")
    return pa.table({c["name"]: _column(columns[c["name"]], c["dtype"]) for c in spec})


def write(folder: Path, steps: dict[str, Any], episodes: dict[str, Any], info: dict[str, Any]) -> None:
    """Write steps.parquet, episodes.parquet and info.json (every schema column required)."""
    schema = load_schema("evaluation")
    files = _files()
    pq.write_table(schema_table(steps, schema["step_columns"], "steps lacks columns"), folder / files["steps"])
    episodes_t = schema_table(episodes, schema["episode_columns"], "episodes lacks columns")
    pq.write_table(episodes_t, folder / files["episodes"])
    (folder / files["info"]).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")


def read(folder: Path) -> EvaluationData:
    """Read an evaluation folder; raise InvalidInputError listing every missing column."""
    files, schema = _files(), load_schema("evaluation")
    try:
        steps = pq.read_table(folder / files["steps"])
        episodes = pq.read_table(folder / files["episodes"])
        info = json.loads((folder / files["info"]).read_text())
    except (OSError, json.JSONDecodeError, pa.ArrowException) as exc:
        raise ArtifactError(f"{folder}: cannot read the evaluation ({exc}); re-run `midle evaluate` with --force") from None
    problems = [f"{files['steps']} lacks '{c['name']}'" for c in schema["step_columns"] if c["name"] not in steps.column_names]
    problems += [f"{files['episodes']} lacks '{c['name']}'" for c in schema["episode_columns"] if c["name"] not in episodes.column_names]
    if problems:
        raise InvalidInputError(f"{folder}: " + "; ".join(problems))
    return EvaluationData(steps, episodes, info)


def read_info(folder: Path) -> dict[str, Any]:
    """The content of info.json (task, learner, baselines, policies)."""
    return read_json(folder / _files()["info"], "the evaluation description", "re-run `midle evaluate` with --force")


def read_steps(folder: Path, columns: list[str]) -> tuple[pa.Table, dict[str, Any]]:
    """Some columns of steps.parquet, and info.json, without reading the rest of the evaluation."""
    files = _files()
    try:
        info: dict[str, Any] = json.loads((folder / files["info"]).read_text())
        steps = pq.read_table(folder / files["steps"], columns=columns)
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{folder}: cannot read the evaluation's steps ({exc}); re-run `midle evaluate`") from None
    return steps, info
