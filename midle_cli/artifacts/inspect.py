"""Read-only views of a store for `midle ls`, `show` and `verify`."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from midle_cli.artifacts import manifest as mf
from midle_cli.artifacts import tags
from midle_cli.artifacts.pointers import is_tag_name
from midle_cli.artifacts.store import KINDS, Artifact, Store, is_artifact_folder
from midle_cli.errors import ArtifactError, UsageError


def listing(store: Store, kind: str | None, where: list[str] | None = None) -> list[dict[str, Any]]:
    """One row per artifact (oldest first), marking each kind's latest and naming its tags; ``where`` keeps KEY=VALUE matches."""
    if kind is not None:
        store.kind_dir(kind)  # an unknown kind is a usage error naming the valid ones
    conditions = _conditions(where or [])
    named = tags.by_artifact(store)
    rows, seen = [], set()
    for k in [kind] if kind else list(KINDS):
        latest = store.latest_id(k)
        for art in store.artifacts(k):
            found = facts(art)
            seen |= set(found)
            if any(found.get(key) != value for key, value in conditions):
                continue
            m = art.record
            rows.append({"kind": k, "id": art.id, "created": m.created, "stage": m.stage, "latest": art.id == latest,
                         "path": str(art.path), "summary": m.summary, "tags": named.get((k, art.id), [])})
    unknown = [key for key, _ in conditions if key not in seen]
    if unknown and seen:
        raise UsageError(f"--where {unknown[0]}=...: no artifact has a field '{unknown[0]}'; fix: use one of "
                         f"{', '.join(sorted(k for k in seen if '.' not in k))} or a setting such as fit.epochs")
    return sorted(rows, key=lambda r: (r["created"], r["kind"], r["id"]))


def _conditions(where: list[str]) -> list[tuple[str, str]]:
    out = []
    for item in where:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--where {item!r}: expected KEY=VALUE, e.g. task=robot-arm or fit.epochs=50")
        out.append((key.strip(), value.strip()))
    return out


def _text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def facts(art: Artifact) -> dict[str, str]:
    """What ``--where`` can match, as text: kind, id, stage, task, every summary entry and every setting as section.key."""
    m = art.manifest
    out = {"kind": art.kind, "id": art.id, "stage": m["stage"]}
    out.update({k: _text(v) for k, v in m["summary"].items() if not isinstance(v, dict)})
    for section, table in m["config"].items():
        if isinstance(table, dict):
            out.update({f"{section}.{k}": _text(v) for k, v in table.items()})
    task = m["config"].get("task", {}).get("name") if isinstance(m["config"].get("task"), dict) else None
    if task or "task" in m["summary"]:
        out["task"] = str(task or m["summary"]["task"])
    return out


def one_line(kind: str, summary: dict[str, Any]) -> str:
    """A short human summary of an artifact for `midle ls`."""
    def num(key: str, fmt: str = ".4g") -> str:
        value = summary.get(key)
        return format(value, fmt) if isinstance(value, (int, float)) else "-"

    if kind == "demos":
        return f"{_task_text(summary)}: {summary.get('episodes', '?')} episodes, {summary.get('frames', '?')} frames"
    if kind == "model":
        err = f", theta error {num('theta_error_best')}" if "theta_error_best" in summary else ""
        return (f"{_task_text(summary)}: best epoch {summary.get('best_epoch', '?')}, val log-lik {num('val_loglik_best')}{err}"
                f"{_trust_text(summary)}")
    if kind == "predictions":
        return (f"{summary.get('episodes', '?')} episodes, {summary.get('frames', '?')} frames, log-lik {num('mean_loglik')} per command"
                f"{_trust_text(summary)}")
    if kind == "policy":
        return f"{summary.get('task', '?')} {summary.get('baseline', '?')}: {summary.get('timesteps', '?')} steps, return {num('mean_return_last')}"
    if kind == "evaluation":
        aucs = [f"{b} {v['theta_error_auc']:.3g}" for b, v in summary.items() if isinstance(v, dict) and "theta_error_auc" in v]
        return "AUC " + ", ".join(aucs) if aucs else ""
    verdicts = summary.get("verdicts", {})
    held = [h for h, v in verdicts.items() if v == "supported"]
    failed = [h for h, v in verdicts.items() if v == "not supported"]
    return f"supported: {' '.join(held) or '-'}; not supported: {' '.join(failed) or '-'}"


def _task_text(summary: dict[str, Any]) -> str:
    """The task and where its demos came from: a task file's label, the source's robot and file, or the simulated learner."""
    what = [v for v in (summary.get("label"), summary.get("robot_type")) if v]
    source = summary.get("source")
    if source:
        what.append(f"{summary.get('format', '')} {Path(str(source).split(' (+')[0]).name}".strip())
    elif summary.get("learner") or summary.get("format"):
        what.append(str(summary.get("learner") or summary.get("format")))
    shown = ", ".join(dict.fromkeys(str(w).split(":")[0][:40] for w in what))  # a task file's label names its robot before a colon
    return f"{summary.get('task', '?')} ({shown})" if shown else str(summary.get("task", "?"))


def _trust_text(summary: dict[str, Any]) -> str:
    """'; trusted', or '; do not trust (first fix)', from a model's or predictions' trust verdict."""
    if "trusted" not in summary:
        return ""
    if summary["trusted"]:
        return "; trusted"
    verdict = str(summary.get("trust", ""))
    first = verdict.split("first fix (", 1)[1].split(")", 1)[0] if "first fix (" in verdict else "?"
    return f"; do not trust ({first})"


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
    if is_artifact_folder(path):
        return store.resolve(mf.Manifest.from_json(mf.read(path)).kind, ref)
    if os.sep in ref:
        raise ArtifactError(f"{path} is not an artifact folder (no {mf.MANIFEST}); fix: give an id or an artifact folder "
                            "(`midle ls` lists them)")
    if is_tag_name(ref):  # through the store's resolve, which holds the artifact as an input
        return store.resolve(store.tagged(ref, None).kind, ref)
    kinds = [k for k in KINDS if any(i.startswith(ref) for i in store.ids(k))]
    if not kinds:
        raise ArtifactError(f"no artifact matches '{ref}' in store {store.root}; fix: `midle ls` lists them")
    if len(kinds) > 1:
        raise ArtifactError(f"'{ref}' matches artifacts of several kinds ({', '.join(kinds)}); fix: add --kind")
    return store.resolve(kinds[0], ref)


def lineage(store: Store, art: Artifact) -> dict[str, Any]:
    """The tree of inputs of an artifact (missing inputs marked)."""
    children = []
    record = art.record
    for inp in record.inputs:
        child = store.find(inp.kind, inp.id) if (store.kind_dir(inp.kind) / inp.id).is_dir() else None
        if child is None:
            children.append({"kind": inp.kind, "id": inp.id, "missing": True, "inputs": []})
        else:
            children.append(lineage(store, child))
    raw = [{"path": r.path, "sha256": r.sha256[:12]} for r in record.raw_inputs]
    return {"kind": art.kind, "id": art.id, "stage": record.stage, "raw_inputs": raw, "inputs": children}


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
                if latest is not None and not store.has(k, latest):
                    problems.append(store.broken_latest(k, latest))
            except ArtifactError as exc:
                problems.append(str(exc))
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
    if ref is None:
        problems.extend(tags.problems(store, kind))  # tags that cannot be read or name an artifact not in the store
    return [f"{a.kind}/{a.id}" for a in targets], problems

