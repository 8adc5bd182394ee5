"""Artifact manifests: what an artifact is, where it came from, and the hash of every file.

A manifest is written in one canonical form (sorted keys, two-space indent) and sealed with
the sha256 of that form without the seal, so any edit of ``manifest.json`` (content or a
single byte of layout) is detected on read. Its structure is ``schemas/manifest.schema.json``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import zipfile
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

import jsonschema

from midle_cli import __version__
from midle_cli.artifacts.schemas import load_schema, validate
from midle_cli.errors import ArtifactError

MANIFEST = "manifest.json"
MANIFEST_VERSION = 1
PICKLED = (".zip", ".pkl", ".pickle")
MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".gif": b"GIF8"}
LIBRARIES = ("torch", "numpy", "pyarrow", "pandas", "stable-baselines3", "mujoco")


class InputRef(NamedTuple):
    """An artifact this one was computed from."""

    kind: str
    id: str
    role: str | None
    digest: str | None
    """The input's content digest when this artifact was made (None in manifests from before digests)."""


class RawInput(NamedTuple):
    """A file outside the store this artifact was computed from."""

    path: str
    sha256: str
    size: int
    role: str | None
    """None for an input log; 'referenced' for a file a log names (a recording's MJCF, meshes)."""


class FileEntry(NamedTuple):
    """One file of the artifact, with its hash (and its rows, for Parquet)."""

    path: str
    sha256: str
    size: int
    rows: int | None


class Manifest(NamedTuple):
    """A read manifest, typed (the fields of schemas/manifest.schema.json that code looks up)."""

    kind: str
    id: str
    created: str
    """UTC time of publication, ISO 8601 (sorts as text)."""
    stage: str
    config: dict[str, Any]
    inputs: tuple[InputRef, ...]
    raw_inputs: tuple[RawInput, ...]
    files: tuple[FileEntry, ...]
    seed: int | None
    summary: dict[str, Any]

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Manifest:
        """The record of a manifest that ``read`` or ``build`` checked against the schema."""
        return cls(
            data["kind"], data["id"], data["created"], data["stage"], data["config"],
            tuple(InputRef(i["kind"], i["id"], i.get("role"), i.get("digest")) for i in data["inputs"]),
            tuple(RawInput(r["path"], r["sha256"], r["size"], r.get("role")) for r in data["raw_inputs"]),
            tuple(FileEntry(f["path"], f["sha256"], f["size"], f.get("rows")) for f in data["files"]),
            data["seed"], data["summary"],
        )

    def input_ids(self, kind: str | None = None, role: str | None = None) -> list[str]:
        """Ids of the inputs of a kind and/or role (all inputs when neither is given), in manifest order."""
        return [i.id for i in self.inputs if kind in (None, i.kind) and role in (None, i.role)]


def canonical_json(obj: Any) -> str:
    """The one serialisation used for manifests and ids."""
    return json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def content_digest(manifest: dict[str, Any]) -> str:
    """sha256 of an artifact's content: every file's path and sha256 (not when or where it was made)."""
    files = sorted((f["path"], f["sha256"]) for f in manifest["files"])
    return hashlib.sha256(canonical_json(files).encode()).hexdigest()


def artifact_id(kind: str, stage: str, config: dict[str, Any], inputs: list[dict[str, str]], raw_inputs: list[dict[str, Any]]) -> str:
    """Id of an artifact: a hash of what determines its content (kind, config, inputs' ids and contents, raw files, code version)."""
    key = {
        "kind": kind,
        "stage": stage,
        "config": config,
        "inputs": sorted(f"{i['kind']}/{i['id']}@{i.get('digest', '')}" for i in inputs),
        "raw_inputs": sorted(r["sha256"] for r in raw_inputs),
        "code": __version__,
        "schema_version": load_schema(kind)["schema_version"],
    }
    return hashlib.sha256(canonical_json(key).encode()).hexdigest()[:16]


def versions() -> dict[str, str]:
    """Versions of Python, this package and the libraries that shape results."""
    out = {"python": platform.python_version(), "midle-cli": __version__}
    for lib in LIBRARIES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[lib] = metadata.version(lib)
    return out


def seal(manifest: dict[str, Any]) -> str:
    """sha256 of the manifest's canonical form without its seal."""
    body = {k: v for k, v in manifest.items() if k != "seal"}
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()


def build(
    *,
    kind: str,
    id: str,
    stage: str,
    config: dict[str, Any],
    inputs: list[dict[str, str]],
    raw_inputs: list[dict[str, Any]],
    files: list[dict[str, Any]],
    seed: int | None,
    summary: dict[str, Any],
    measured: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A sealed, schema-valid manifest (with ``measured`` wall times only where a stage gives them)."""
    manifest: dict[str, Any] = {
        "manifest_version": MANIFEST_VERSION,
        "kind": kind,
        "id": id,
        "schema_version": load_schema(kind)["schema_version"],
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "stage": stage,
        "config": config,
        "inputs": inputs,
        "raw_inputs": raw_inputs,
        "files": sorted(files, key=lambda f: f["path"]),
        "seed": seed,
        "versions": versions(),
        "summary": summary,
    }
    if measured is not None:
        manifest["measured"] = measured
    manifest["seal"] = seal(manifest)
    validate(manifest, "manifest")
    return manifest


def bad_path(rel: str) -> str | None:
    """Why a manifest's file path is not a plain relative path inside its artifact, or None when it is."""
    parts = rel.split("/")
    if not rel or rel.startswith("/") or "\\" in rel or ":" in parts[0] or "\0" in rel:
        return "is not a relative POSIX path"
    if any(p in ("", ".", "..") for p in parts):
        return "has an empty, '.' or '..' part"
    if rel == MANIFEST:
        return "names the manifest itself"
    return None


def not_its_format(path: Path) -> str | None:
    """Why a file is not what its name says (Parquet, JSON, tensors, a picture, text), or None; read, never executed.

    The hashes only say a file is the one sealed; this says it is of its kind, so a planted file
    (a pickle renamed ``.parquet``) is refused before any reader sees it.
    """
    suffix = path.suffix.lower()
    if suffix in PICKLED:
        return "is a format that loading would unpickle (a stable-baselines3 zip or a pickle), which midle never reads"
    if suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            pq.read_metadata(path)
        except (OSError, pa.ArrowException):
            return "is not a Parquet file"
    elif suffix in (".json", ".jsonl"):
        try:
            text = path.read_text(encoding="utf-8")
            for line in (text.splitlines() if suffix == ".jsonl" else [text]):
                if line.strip() or suffix == ".json":
                    json.loads(line)
        except (UnicodeDecodeError, ValueError, RecursionError):
            return "is not a JSON file"
    elif suffix == ".pt":
        if not zipfile.is_zipfile(path):
            return "is not a file of tensors (torch.save's zip)"
        from midle_cli.artifacts.policy_io import tensor_problem  # the loaders' own check: torch.load with weights_only

        why = tensor_problem(path)
        if why is not None:
            return f"is {why}, as the loaders read it (weights_only)"
    elif suffix in MAGIC:
        with open(path, "rb") as fh:
            if not fh.read(8).startswith(MAGIC[suffix]):
                return f"is not a {suffix[1:].upper()} picture"
    elif suffix in (".md", ".html", ".txt", ".csv", ".toml", ".svg"):
        try:
            path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            return "is not UTF-8 text"
    return None


def check_files(folder: Path, manifest: dict[str, Any]) -> list[str]:
    """Every problem of an artifact's files: missing, changed, unreadable, a symlink, or on disk but not listed."""
    problems = []
    listed = {f["path"]: f for f in manifest["files"]}
    root = folder.resolve()
    for rel, entry in listed.items():
        file = folder / rel
        try:
            if file.is_symlink() or (file.exists() and not file.resolve().is_relative_to(root)):
                problems.append(f"{file} is a symlink (or under one); an artifact holds plain files only: re-run its stage with --force")
            elif not file.is_file():
                problems.append(f"{file} is missing; re-run its stage with --force")
            elif file.stat().st_size != entry["size"] or sha256_file(file) != entry["sha256"]:
                problems.append(f"{file} does not match its hash in the manifest (truncated or edited); re-run its stage with --force")
            elif (why := not_its_format(file)) is not None:
                problems.append(f"{file} {why}; nothing in it was run: re-run its stage with --force")
        except OSError as exc:
            problems.append(f"{file} cannot be read ({exc.strerror or exc}); fix: make it readable, or re-run its stage with --force")
    for dirpath, dirnames, filenames in os.walk(folder, onerror=lambda exc: problems.append(
            f"{exc.filename} cannot be listed ({exc.strerror}); fix: make it readable")):
        here = Path(dirpath)
        for name in sorted(dirnames + filenames):
            path = here / name
            rel = path.relative_to(folder).as_posix()
            if path.is_symlink() and rel not in listed:
                problems.append(f"{path} is a symlink; an artifact holds plain files only: remove it")
            elif name in filenames and rel != MANIFEST and rel not in listed:
                problems.append(f"{path} is not listed in the manifest; remove it")
    return problems


def read(folder: Path) -> dict[str, Any]:
    """Read and check a manifest: JSON, canonical bytes, seal and schema; raise ArtifactError naming the file."""
    path = folder / MANIFEST
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ArtifactError(f"{path} is missing; the artifact is incomplete: delete {folder} or re-run its stage with --force") from None
    except PermissionError as exc:
        raise ArtifactError(f"{path} cannot be read ({exc.strerror}); fix: make it readable") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path} cannot be read ({getattr(exc, 'strerror', None) or exc}); re-run its stage with --force") from None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ArtifactError(
            f"{path} is not valid JSON ({exc.msg}, line {exc.lineno}); it was truncated or edited: re-run its stage with --force"
        ) from None
    except (RecursionError, ValueError):
        raise ArtifactError(f"{path} nests too deep or holds an integer too long to read; it was edited: "
                            "re-run its stage with --force") from None
    try:
        sealed = isinstance(manifest, dict) and manifest.get("seal") == seal(manifest) and canonical_json(manifest) == text
    except (RecursionError, ValueError):  # a number such as 1e999999 reads as infinity, which no manifest holds
        sealed = False
    if not sealed:
        raise ArtifactError(f"{path} was modified after it was written (seal mismatch); re-run its stage with --force")
    try:
        validate(manifest, "manifest")
    except jsonschema.ValidationError as exc:
        raise ArtifactError(f"{path} does not follow schemas/manifest.schema.json ({exc.message[:200]})") from None
    bad = [f"'{f['path'][:80]}' {why}" for f in manifest["files"] if (why := bad_path(f["path"]))]
    if bad:
        raise ArtifactError(f"{path} lists files outside the artifact: {'; '.join(bad[:3])}; nothing was read from them; "
                            "fix: delete the artifact, or re-run its stage with --force")
    return manifest
