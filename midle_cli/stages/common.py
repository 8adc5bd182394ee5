"""What every stage shares: its result record and the up-to-date check."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple, TypeVar

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError, InvalidInputError
from midle_cli.model import Sequences, pad_episodes
from midle_cli.tasks import Task

Progress = Callable[..., None]  # (done, total[, description])
R = TypeVar("R")


class StageResult(NamedTuple):
    """The artifact a stage produced or found, and whether it was already there."""

    artifact: Artifact
    up_to_date: bool
    summary: dict[str, Any]

    def as_json(self) -> dict[str, Any]:
        """The stable --json form of a stage's result."""
        art = self.artifact
        return {
            "artifact": {"kind": art.kind, "id": art.id, "path": str(art.path)},
            "up_to_date": self.up_to_date,
            **self.summary,
        }


def existing(store: Store, kind: str, id: str, force: bool) -> StageResult | None:
    """The verified artifact with this id when it exists and ``force`` is off; it becomes ``latest``.

    It is held (so gc keeps it) before it is verified, and ``latest`` names it only while it is held.
    """
    if force:
        return None
    found = store.find(kind, id)
    if found is None or not store.hold(found):
        return None
    problems = store.verify(found, check_lineage=False)
    if problems:
        raise ArtifactError(problems[0].replace("re-run its stage with --force", "re-run with --force to rebuild it"))
    with store.lock():
        store.set_latest(kind, id)
    return StageResult(found, True, found.record.summary)


def loaded(store: Store, kind: str, ref: str | Artifact | None) -> Artifact:
    """An input artifact: as given when the stage's resolve_settings already loaded (and verified) it, else loaded now."""
    return ref if isinstance(ref, Artifact) else store.load(kind, ref)


def holds_inputs(run: Callable[..., R]) -> Callable[..., R]:
    """Wrap a stage's ``run(resolved, store, ...)`` so the artifacts it reads stay held (gc keeps them) until it returns."""

    @functools.wraps(run)
    def wrapper(resolved: Any, store: Store, *args: Any, **kwargs: Any) -> R:
        with store.holding():
            return run(resolved, store, *args, **kwargs)

    return wrapper


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with n intra-op threads: small batched tensors are fastest, and unaffected by busy cores, on one.

    Stages pass 1. Two threads change a fit's bytes (35 of the 41 weight tensors after two lander
    epochs), and a Dask worker has one core, so only one thread gives the same artifact on every
    backend. Measured on this 2-core machine, loaded (load average 6 to 14), best of 4: a lander fit
    epoch 0.059 s on 1 thread against 1.84 s on 2, PPO 1,804 against 69 steps/s; on idle cores 2
    threads were 1.7x faster for the epoch (0.041 s against 0.070 s, the speed table's before column).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def model_task(meta: dict[str, Any]) -> Task:
    """The task a model was fitted to, rebuilt from its model.json."""
    return TaskRecord.from_json(meta.get("task") or {}, "model.json").build()


def to_sequences(data: demos_io.DemosData, episodes: list[int], task: Task, source: str) -> Sequences:
    """Padded sequences of the chosen episodes, checked against the task's sizes."""
    names = {"x": "observation.state", "u_h": "action", "x_next": "observation.next_state", "goal": "observation.goal"}
    width = {"x": task.n, "u_h": task.m, "x_next": task.n, "goal": task.n}
    for key, column in names.items():
        got = data.frames[column].shape[1]
        if got != width[key]:
            raise InvalidInputError(f"{source}: column '{column}' has {got} entries, task {task.name} needs {width[key]}")
    starts, lengths = data.episodes["dataset_from_index"], data.episodes["length"]
    rows = np.concatenate([np.arange(starts[e], starts[e] + lengths[e]) for e in episodes])
    columns = {key: data.frames[column][rows] for key, column in names.items()}
    if "learner.theta" in data.frames and data.frames["learner.theta"].shape[1] == task.layout.dim:
        columns["theta"] = data.frames["learner.theta"][rows]
    return pad_episodes(columns, [int(lengths[e]) for e in episodes])


def trust_block(task: Task, model: Any, data: demos_io.DemosData, episodes: list[int], seq: Sequences, heldout: list[int],
                belief: Any = None, scores: Any = None) -> dict[str, Any]:
    """model.json's and the predictions' trust block: the checks of theta^ on ``seq`` (``episodes`` of ``data``), with the
    commands that moved the robot (action.executed); ``heldout`` are positions in ``episodes``."""
    from midle_cli.model.trust import assess

    starts, lengths = data.episodes["dataset_from_index"], data.episodes["length"]
    rows = np.concatenate([np.arange(starts[e], starts[e] + lengths[e]) for e in episodes])
    executed = data.frames["action.executed"][rows]
    padded = pad_episodes({"x": executed, "u_h": executed, "x_next": executed, "goal": executed}, [int(lengths[e]) for e in episodes])
    with torch.no_grad():
        return assess(task, model, seq, executed=padded.u_h, heldout=heldout, belief=belief, scores=scores).as_json()
