"""The task an artifact of any kind recorded, read from its own file (demos' info.json, model.json, policy.json, ...)."""

from __future__ import annotations

from pathlib import Path

from midle_cli.artifacts import demos, evaluation_io, model_io, policy_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError


def task_of(kind: str, folder: Path) -> TaskRecord:
    """The task recorded in an artifact of ``kind`` at ``folder`` (demos, model, policy or evaluation)."""
    if kind == "demos":
        block = demos.read_info(folder)["midle"].get("task")
    elif kind == "model":
        block = model_io.read_meta(folder).get("task")
    elif kind == "policy":
        block = policy_io.read_info(folder).get("task")
    elif kind == "evaluation":
        block = evaluation_io.read_info(folder).get("task")
    else:
        raise ArtifactError(f"{folder}: a {kind} artifact records no task; expected demos, model, policy or evaluation")
    return TaskRecord.from_json(block or {}, f"{kind} {folder.name}")
