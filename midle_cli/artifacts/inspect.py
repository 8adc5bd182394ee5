"""Read-only views of a store for `midle ls`, `show` and `verify`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from midle_cli.artifacts import manifest as mf
from midle_cli.artifacts.store import KINDS, Artifact, Store
from midle_cli.errors import ArtifactError, UsageError


def listing(store: Store, kind: str | None) -> list[dict[str, Any]]:
    """One row per artifact (oldest first), marking each kind's latest."""
    kinds = [kind] if kind else list(KINDS)
    rows = []
    for k in kinds:
        latest = store.latest_id(k)
        for id in store.ids(k):
            art = store.find(k, id)
            if art is None:
                continue
            m = art.manifest
            rows.append({"kind": k, "id": id, "created": m["created"], "stage": m["stage"], "latest": id == latest,
                         "path": str(art.path), "summary": m["summary"]})
    return sorted(rows, key=lambda r: (r["created"], r["kind"], r["id"]))


def find_any(store: Store, ref: str, kind: str | None) -> Artifact:
    """Resolve ``ref`` in one kind, or in every kind when it names exactly one artifact."""
    if kind:
        return store.resolve(kind, ref)
    if not ref.strip():
        raise UsageError("an empty artifact reference matches every artifact; fix: give an id, a unique id prefix or a folder "
                         "(`midle ls` lists them)")
    if ref == "latest":
        raise UsageError(f"'latest' needs a kind; fix: add --kind ({', '.join(KINDS)})")
    path = Path(ref)
    if path.is_dir() and (path / mf.MANIFEST).exists():
        return store.resolve(mf.read(path)["kind"], ref)
    if os.sep in ref:
        raise ArtifactError(f"{path} is not an artifact folder (no {mf.MANIFEST}); fix: give an id or an artifact folder "
                            "(`midle ls` lists them)")
    kinds = [k for k in KINDS if any(i.startswith(ref) for i in store.ids(k))]
    if not kinds:
        raise ArtifactError(f"no artifact matches '{ref}' in store {store.root}; fix: `midle ls` lists them")
    if len(kinds) > 1:
        raise ArtifactError(f"'{ref}' matches artifacts of several kinds ({', '.join(kinds)}); fix: add --kind")
    return store.resolve(kinds[0], ref)


def lineage(store: Store, art: Artifact) -> dict[str, Any]:
    """The tree of inputs of an artifact (missing inputs marked)."""
    children = []
    for inp in art.manifest["inputs"]:
        child = store.find(inp["kind"], inp["id"]) if (store.kind_dir(inp["kind"]) / inp["id"]).is_dir() else None
        if child is None:
            children.append({"kind": inp["kind"], "id": inp["id"], "missing": True, "inputs": []})
        else:
            children.append(lineage(store, child))
    raw = [{"path": r["path"], "sha256": r["sha256"][:12]} for r in art.manifest["raw_inputs"]]
    return {"kind": art.kind, "id": art.id, "stage": art.manifest["stage"], "raw_inputs": raw, "inputs": children}


def render_tree(tree: dict[str, Any], indent: str = "") -> list[str]:
    """Lines of an indented lineage tree."""
    missing = " (missing)" if tree.get("missing") else ""
    lines = [f"{indent}{tree['kind']} {tree['id']}{missing}"]
    for raw in tree.get("raw_inputs", []):
        lines.append(f"{indent}  file {raw['path']} sha256 {raw['sha256']}...")
    for child in tree["inputs"]:
        lines.extend(render_tree(child, indent + "  "))
    return lines


def verify(store: Store, ref: str | None, kind: str | None) -> tuple[list[str], list[str]]:
    """(checked ids, problems) for one artifact or the whole store."""
    if ref is None:
        targets: list[Artifact] = []
        problems: list[str] = []
        for k in [kind] if kind else list(KINDS):
            try:
                latest = store.latest_id(k)
            except ArtifactError as exc:
                latest = None
                problems.append(str(exc))
            if latest is not None and not (store.kind_dir(k) / latest).is_dir():
                problems.append(store.broken_latest(k, latest))
            try:
                ids = store.ids(k)
            except ArtifactError as exc:
                problems.append(str(exc))
                continue
            for id in ids:
                try:
                    found = store.find(k, id)
                except ArtifactError as exc:
                    problems.append(str(exc))
                    continue
                if found is not None:
                    targets.append(found)
    else:
        targets, problems = [find_any(store, ref, kind)], []
    for art in targets:
        problems.extend(store.verify(art))
    return [f"{a.kind}/{a.id}" for a in targets], problems
