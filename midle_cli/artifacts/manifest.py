"""Artifact manifests: what an artifact is, where it came from, and the hash of every file.

A manifest is written in one canonical form (sorted keys, two-space indent) and sealed with
the sha256 of that form without the seal, so any edit of ``manifest.json`` (content or a
single byte of layout) is detected on read. Its structure is ``schemas/manifest.schema.json``.
"""

from __future__ import annotations

import hashlib
import json
import platform
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import jsonschema

from midle_cli import __version__
from midle_cli.artifacts.schemas import load_schema, validate
from midle_cli.errors import ArtifactError

MANIFEST = "manifest.json"
MANIFEST_VERSION = 1
LIBRARIES = ("torch", "numpy", "pyarrow", "pandas", "stable-baselines3", "mujoco")


def canonical_json(obj: Any) -> str:
    """The one serialisation used for manifests and ids."""
    return json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def artifact_id(kind: str, stage: str, config: dict[str, Any], inputs: list[dict[str, str]], raw_inputs: list[dict[str, Any]]) -> str:
    """Id of an artifact: a hash of what determines its content (kind, config, inputs, code version)."""
    key = {
        "kind": kind,
        "stage": stage,
        "config": config,
        "inputs": sorted(f"{i['kind']}/{i['id']}" for i in inputs),
        "raw_inputs": sorted(r["sha256"] for r in raw_inputs),
        "code": __version__,
        "schema_version": load_schema(kind)["schema_version"],
    }
    return hashlib.sha256(canonical_json(key).encode()).hexdigest()[:16]


def versions() -> dict[str, str]:
    """Versions of Python, this package and the libraries that shape results."""
    out = {"python": platform.python_version(), "midle-cli": __version__}
    for lib in LIBRARIES:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            pass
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
) -> dict[str, Any]:
    """A sealed, schema-valid manifest."""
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
    manifest["seal"] = seal(manifest)
    validate(manifest, "manifest")
    return manifest


def read(folder: Path) -> dict[str, Any]:
    """Read and check a manifest: JSON, canonical bytes, seal and schema; raise ArtifactError naming the file."""
    path = folder / MANIFEST
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ArtifactError(f"{path} is missing; the artifact is incomplete: delete {folder} or re-run its stage with --force") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path} cannot be read ({exc}); re-run its stage with --force") from None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ArtifactError(
            f"{path} is not valid JSON ({exc.msg}, line {exc.lineno}); it was truncated or edited: re-run its stage with --force"
        ) from None
    if not isinstance(manifest, dict) or manifest.get("seal") != seal(manifest) or canonical_json(manifest) != text:
        raise ArtifactError(f"{path} was modified after it was written (seal mismatch); re-run its stage with --force")
    try:
        validate(manifest, "manifest")
    except jsonschema.ValidationError as exc:
        raise ArtifactError(f"{path} does not follow schemas/manifest.schema.json ({exc.message})") from None
    return manifest
