"""`midle gc`: remove the artifacts that no ``latest`` or tag lineage needs.

Kept: every kind's ``latest``, every tagged artifact, every artifact a running stage holds as an
input (its shared lock, see ``locks``), and, transitively, every input of a kept artifact (a report keeps its
evaluation, which keeps its policies, their model and its demos), plus with ``keep`` the
``keep`` newest artifacts of each kind and their lineage. Everything else goes. Removal holds the
store's lock (no stage publishes meanwhile) and is crash-safe: each artifact folder is first
renamed into ``<store>/.tmp/`` (one atomic step: it is either in place or gone from view), then
deleted; a gc killed half way leaves only ``.tmp`` entries that the next writer clears.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from typing import Any, NamedTuple

from midle_cli.artifacts import locks
from midle_cli.artifacts.pipeline_lock import pipeline_lock
from midle_cli.artifacts.pointers import all_tags, fsync_path
from midle_cli.artifacts.store import KINDS, TMP, Artifact, Store, age, unwritable
from midle_cli.errors import ArtifactError, require


class GcPlan(NamedTuple):
    """What gc keeps and what it removes."""

    kept: list[Artifact]
    removed: list[Artifact]
    sizes: dict[str, int]
    """Bytes of each removed artifact, by ``kind/id``."""
    warnings: tuple[str, ...] = ()
    """Tags that keep nothing: unreadable, or naming an artifact the store does not hold."""

    def as_json(self, dry_run: bool) -> dict[str, Any]:
        """The --json form: removed (or would-be removed) artifacts with their sizes, and the count kept."""
        rows = [{"kind": a.kind, "id": a.id, "path": str(a.path), "bytes": self.sizes[f"{a.kind}/{a.id}"]} for a in self.removed]
        return {"dry_run": dry_run, "removed": rows, "kept": len(self.kept), "freed_bytes": sum(r["bytes"] for r in rows),
                "warnings": list(self.warnings)}

    def text(self, dry_run: bool) -> str:
        """One line per artifact removed, then the totals."""
        verb = "would remove" if dry_run else "removed"
        out = self.as_json(dry_run)
        lines = [f"{verb} {r['kind']} {r['id']} ({r['bytes'] / 1e6:.2f} MB)" for r in out["removed"]]
        lines.append(f"{verb} {len(self.removed)} artifact(s), {out['freed_bytes'] / 1e6:.2f} MB; kept {len(self.kept)}")
        return "\n".join(lines)


def _all(store: Store) -> dict[tuple[str, str], Artifact]:
    """Every artifact by (kind, id); an unreadable manifest stops gc, since its lineage cannot be known."""
    out = {}
    for kind in KINDS:
        for id in store.ids(kind):
            try:
                art = store.find(kind, id)
            except ArtifactError as exc:
                raise ArtifactError(f"gc cannot tell what {kind}/{id} depends on: {exc}; fix: `midle verify`, then rebuild or delete it") from None
            if art is not None:
                out[(kind, id)] = art
    return out


def plan(store: Store, keep: int = 0) -> GcPlan:
    """The artifacts referenced by a ``latest`` or a tag's lineage (or among the ``keep`` newest of a kind), and the rest."""
    arts = _all(store)
    roots: list[tuple[str, str | None]] = [(k, store.latest_id(k)) for k in KINDS if store.latest_id(k) is not None]
    broken: list[str] = []
    roots += [(t.kind, t.id) for t in all_tags(store.root, broken)]
    roots += [key for key in arts if locks.in_use(store.root, *key)]
    for kind in KINDS:
        newest = sorted((a for a in arts.values() if a.kind == kind), key=age, reverse=True)
        roots += [(a.kind, a.id) for a in newest[:keep]]
    needed: set[tuple[str, str]] = set()
    todo = [r for r in roots if r in arts]
    while todo:
        key = todo.pop()
        if key in needed:
            continue
        needed.add(key)
        todo += [(i.kind, i.id) for i in arts[key].record.inputs if (i.kind, i.id) in arts]
    kept = [a for k, a in arts.items() if k in needed]
    removed = sorted((a for k, a in arts.items() if k not in needed), key=lambda a: (KINDS.index(a.kind), *age(a)))
    dangling = [f"tag '{t.name}' names {t.kind} {t.id}, which is not in the store, so it keeps nothing; fix: `midle untag {t.name}`"
                for t in all_tags(store.root) if (t.kind, t.id) not in arts]
    sizes = {f"{a.kind}/{a.id}": sum(p.stat().st_size for p in a.path.rglob("*") if p.is_file()) for a in removed}
    return GcPlan(kept, removed, sizes, tuple(broken + dangling))


def collect(store: Store, keep: int = 0, dry_run: bool = False, wait: float = 0.0) -> GcPlan:
    """Plan and, unless ``dry_run``, remove what the plan says, holding the pipeline lock (``wait`` s at most) and the store's lock."""
    require(not keep < 0, "--keep", ">= 0", keep, "--keep 0 keeps only the latest lineages")
    if dry_run or not store.root.is_dir():
        return plan(store, keep)
    with pipeline_lock(store.root, wait, "midle gc"), store.lock():
        found = plan(store, keep)
        store.clean_tmp()
        trash = []
        for art in found.removed:
            target = store.root / TMP / f"gc-{art.kind}-{art.id}-{uuid.uuid4().hex}"
            try:
                target.parent.mkdir(exist_ok=True)
                os.rename(art.path, target)
            except OSError as exc:
                raise unwritable(store.root, exc) from None
            trash.append(target)
            with contextlib.suppress(OSError):  # no stage holds it (checked under the store lock we hold)
                locks.input_lock_path(store.root, art.kind, art.id).unlink()
        for kind in {a.kind for a in found.removed}:
            fsync_path(store.kind_dir(kind))
    for folder in trash:
        shutil.rmtree(folder, ignore_errors=True)
    return found
