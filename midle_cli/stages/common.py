"""What every stage shares: its result record and the up-to-date check."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple, TypeVar

import torch

from midle_cli.artifacts import Artifact, Store
from midle_cli.errors import ArtifactError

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
    return StageResult(found, True, found.manifest["summary"])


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
    """Run with n intra-op threads: small batched tensors are fastest, and unaffected by busy cores, on one."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
