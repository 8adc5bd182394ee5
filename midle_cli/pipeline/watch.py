"""`midle ingest --watch-dir DIR`: ingest only the logs in a folder that no demos artifact holds yet.

A log counts as ingested when its sha256 is among the ``raw_inputs`` of any demos artifact in the
store, whatever its name or folder was then, so renaming or copying a log back does not ingest it
twice. Hidden files (a leading dot: what copy tools write to before renaming) are never read; drop
logs into the folder with ``mv`` (atomic) rather than writing them in place.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from midle_cli import ingest as readers
from midle_cli.artifacts import Artifact, Store
from midle_cli.config import IngestConfig
from midle_cli.errors import UsageError
from midle_cli.ingest import mapping as mapping_io
from midle_cli.settings import Resolved
from midle_cli.stages import ingest as ingest_stage
from midle_cli.stages.common import Progress, StageResult

KIND = "demos"


class Scan(NamedTuple):
    """The logs of a watched folder: those not ingested yet, and how many were."""

    folder: Path
    new: list[Path]
    seen: int


class WatchResult(NamedTuple):
    """What `ingest --watch-dir` did: the scan, and the stage's result when there was something new."""

    scan: Scan
    result: StageResult | None

    def as_json(self) -> dict[str, Any]:
        """The --json form: the stage's object, or artifact null when nothing was new."""
        counts = {"watch_dir": str(self.scan.folder), "new_logs": len(self.scan.new), "already_ingested": self.scan.seen}
        if self.result is None:
            return {"artifact": None, "up_to_date": True, **counts}
        return {**self.result.as_json(), **counts}

    def text(self) -> str:
        """The line(s) printed without --json."""
        if self.result is None:
            return f"nothing new in {self.scan.folder} ({self.scan.seen} log(s) already ingested)"
        return f"{len(self.scan.new)} new log(s) in {self.scan.folder}\n" + ingest_stage.summary_text(self.result)


def ingested_hashes(store: Store) -> set[str]:
    """The sha256 of every raw input file of every demos artifact in the store."""
    return {r.sha256 for art in store.artifacts(KIND) for r in art.record.raw_inputs if r.role is None}


def _format(resolved: Resolved[IngestConfig]) -> str:
    """The one format the folder's logs are read as: --format, else the mapping's [source] format, else from each name."""
    cfg = resolved.stage
    if cfg.format != "auto":
        return str(cfg.format)
    return mapping_io.load(Path(cfg.mapping) if cfg.mapping else None).format or "auto"


def scan(store: Store, folder: Path, resolved: Resolved[IngestConfig]) -> Scan:
    """The log files under ``folder`` (of the ingest's format) whose content the store has not ingested."""
    if not folder.is_dir():
        raise UsageError(f"--watch-dir {folder} is not a folder; fix: create it, or give the folder the logs are dropped into")
    fmt = _format(resolved)
    logs = [p for p in readers.input_files([folder]) if (readers.format_of(p) or "") == fmt or fmt == "auto" and readers.format_of(p)]
    known = ingested_hashes(store)
    new, hashes, seen = [], set(), 0
    for path in logs:
        digest = ingest_stage.input_digest(path)
        if digest in known:
            seen += 1
        elif digest not in hashes:
            hashes.add(digest)
            new.append(path)
    return Scan(folder, new, seen)


def newest_from(store: Store, folder: Path) -> Artifact | None:
    """The newest demos artifact whose raw inputs all came from ``folder`` (what the cron chain last ingested)."""
    root = folder.resolve()

    def from_folder(art: Artifact) -> bool:
        raw = [r for r in art.record.raw_inputs if r.role is None]  # the logs, not the files they reference
        return bool(raw) and all(Path(r.path).is_relative_to(root) for r in raw)

    return store.newest(KIND, where=from_folder)


def run(resolved: Resolved[IngestConfig], store: Store, folder: Path, *, paths: list[Path] | None = None, force: bool = False,
        progress: Progress | None = None) -> WatchResult:
    """Ingest the new logs of ``folder`` into one demos artifact; nothing new: no artifact, and it says so."""
    if paths:
        raise UsageError(f"give either log paths ({paths[0]} ...) or --watch-dir {folder}, not both")
    found = scan(store, folder, resolved)
    if not found.new:
        return WatchResult(found, None)
    return WatchResult(found, ingest_stage.run(resolved, store, paths=found.new, force=force, progress=progress))
