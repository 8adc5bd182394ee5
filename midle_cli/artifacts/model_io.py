"""Read and write ``model`` artifacts (schemas/model.schema.json)."""

from __future__ import annotations

import json
import pickle
import re
import warnings
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from midle_cli.artifacts.schemas import read_json
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.identity import recorded
from midle_cli.model import EpochRecord, FPhi, ModelConfig, ModelEnsemble, form_of

WEIGHTS, META, CURVE, VALIDATION = "weights.pt", "model.json", "curve.parquet", "validation.parquet"


def write(
    folder: Path, model: FPhi, meta: dict[str, Any], curve: list[EpochRecord], validation: dict[str, list[Any]]
) -> None:
    """Write the weights, model.json (with the model config), the curve and the validation scores.

    An ensemble's weights are one state dict whose keys are ``members.<k>.<name>``; its
    model.json holds an ``ensemble`` block (``members``: K, ...) that ``read`` goes by.
    """
    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, folder / WEIGHTS)
    (folder / META).write_text(json.dumps({"model_config": recorded(model.cfg), **meta}, indent=2, sort_keys=True) + "\n")
    pq.write_table(pa.table({name: [getattr(r, name) for r in curve] for name in EpochRecord._fields}), folder / CURVE)
    pq.write_table(pa.table(validation), folder / VALIDATION)


def read(folder: Path) -> tuple[FPhi, dict[str, Any]]:
    """The model or ensemble (in eval mode, on the CPU) and the content of model.json."""
    try:
        meta = json.loads((folder / META).read_text())
        cfg = meta["model_config"]
        config = ModelConfig(**{**cfg, "theta_low": tuple(cfg["theta_low"]), "theta_high": tuple(cfg["theta_high"])})
        members = int(meta.get("ensemble", {}).get("members", 1))
        if members < 1:
            raise ValueError(f"ensemble.members is {members}, expected at least 1")
        form = form_of(config.arch)
        task = TaskRecord.from_json(meta["task"], str(folder / META)).build() if form.reads_task else None  # its own constants
        model: FPhi = form.build(config, task) if members == 1 else ModelEnsemble([form.build(config, task) for _ in range(members)])
        with warnings.catch_warnings():  # torch warns about the pickle protocol of a foreign file before refusing it
            warnings.simplefilter("ignore")
            state = torch.load(folder / WEIGHTS, map_location="cpu", weights_only=True)
        model.load_state_dict(_without_unused(state, form.unused_weights))
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, EOFError, RecursionError, pickle.UnpicklingError,
            UsageError) as exc:  # UsageError: a recorded task that no longer builds
        reason = str(exc).splitlines()[0][:200] if str(exc) else ""
        raise ArtifactError(f"{folder}: cannot load the model ({type(exc).__name__}: {reason}); nothing in it was run; "
                            "re-run `midle fit` with --force") from None
    model.eval()
    return model, meta


def _without_unused(state: Any, unused: tuple[str, ...]) -> Any:
    """The state dict without the weights a form stored before it left them out (``Form.unused_weights``: any member's)."""
    if not isinstance(state, dict) or not unused:
        return state
    return {k: v for k, v in state.items() if not re.sub(r"^members\.\d+\.", "", k).startswith(unused)}


def read_meta(folder: Path) -> dict[str, Any]:
    """The content of model.json."""
    return read_json(folder / META, "the model description", "re-run `midle fit` with --force")


def read_curve(folder: Path) -> dict[str, list[Any]]:
    """The training curve as columns."""
    return pq.read_table(folder / CURVE).to_pydict()


def read_validation(folder: Path) -> dict[str, list[Any]]:
    """The validation episodes' scores as columns."""
    return pq.read_table(folder / VALIDATION).to_pydict()
