"""The training curve of a PPO policy artifact: ``curve.parquet``, one row per PPO update (schemas/policy.schema.json)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.errors import ArtifactError

CURVE = "curve.parquet"
COLUMNS = ("update", "timesteps", "return_mean", "return_effort", "return_rest")


def write_curve(folder: Path, rows: dict[str, list[Any]]) -> None:
    """Write the curve's columns (every one of COLUMNS) to ``folder/curve.parquet``."""
    types = {"update": pa.int64(), "timesteps": pa.int64()}
    pq.write_table(pa.table({name: pa.array(rows[name], type=types.get(name, pa.float64())) for name in COLUMNS}), folder / CURVE)


def read_curve(folder: Path) -> dict[str, list[Any]] | None:
    """The curve as columns, or None for a policy without one (a planner, or one trained before curves were kept)."""
    path = folder / CURVE
    if not path.exists():
        return None
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise ArtifactError(f"{path}: cannot read the training curve ({exc}); re-run `midle teach` with --force") from None
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise ArtifactError(f"{path}: lacks columns {missing}; re-run `midle teach` with --force")
    return {c: table.column(c).to_pylist() for c in COLUMNS}
