"""Read and write ``model`` artifacts (schemas/model.schema.json)."""

from __future__ import annotations

import json
import pickle
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.model import GRADIENT_ARCHS, EpochRecord, FPhi, ModelConfig, ModelEnsemble, build_model, goal_relative_predictor

WEIGHTS, META, CURVE, VALIDATION = "weights.pt", "model.json", "curve.parquet", "validation.parquet"


def write(
    folder: Path, model: FPhi, meta: dict[str, Any], curve: list[EpochRecord], validation: dict[str, list[Any]]
) -> None:
    """Write the weights, model.json (with the model config), the curve and the validation scores.

    An ensemble's weights are one state dict whose keys are ``members.<k>.<name>``; its
    model.json holds an ``ensemble`` block (``members``: K, ...) that ``read`` goes by.
    """
    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, folder / WEIGHTS)
    config = asdict(model.cfg)
    if not config["confidence"]:  # a model without the confidence head keeps the model.json of models made before it
        del config["confidence"]
    (folder / META).write_text(json.dumps({"model_config": config, **meta}, indent=2, sort_keys=True) + "\n")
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
        task = TaskRecord.from_json(meta["task"], str(folder / META)).build() if config.arch in (*GRADIENT_ARCHS, "bayes-step") else None
        predictor = goal_relative_predictor(task) if task is not None and config.arch in GRADIENT_ARCHS else None  # the task's own prediction
        evidence = task.goal_relative_evidence if task is not None and config.arch == "bayes-step" else None
        model: FPhi = build_model(config, predictor, evidence) if members == 1 else \
            ModelEnsemble([build_model(config, predictor, evidence) for _ in range(members)])
        with warnings.catch_warnings():  # torch warns about the pickle protocol of a foreign file before refusing it
            warnings.simplefilter("ignore")
            state = torch.load(folder / WEIGHTS, map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, EOFError, RecursionError, pickle.UnpicklingError,
            UsageError) as exc:  # UsageError: a recorded task that no longer builds
        reason = str(exc).splitlines()[0][:200] if str(exc) else ""
        raise ArtifactError(f"{folder}: cannot load the model ({type(exc).__name__}: {reason}); nothing in it was run; "
                            "re-run `midle fit` with --force") from None
    model.eval()
    return model, meta


def read_meta(folder: Path) -> dict[str, Any]:
    """The content of model.json."""
    try:
        meta: dict[str, Any] = json.loads((folder / META).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{folder / META}: cannot read the model description ({exc}); re-run `midle fit` with --force") from None
    return meta


def read_curve(folder: Path) -> dict[str, list[Any]]:
    """The training curve as columns."""
    return pq.read_table(folder / CURVE).to_pydict()


def read_validation(folder: Path) -> dict[str, list[Any]]:
    """The validation episodes' scores as columns."""
    return pq.read_table(folder / VALIDATION).to_pydict()
