"""The live sessions' logs: append-only JSON lines, fsynced by a thread of their own, in ``<store>/live/<run>/``.

A server run is a folder ``<store>/live/<run>/`` holding one ``<session>.jsonl`` per session and
``run.lock``, an advisory lock its process holds while it serves (so a run whose lock can be taken
is over: ended, or killed). Each log line is one record: ``{"e": "hello", ...}`` first, then a
``step`` per step, ``pause`` / ``resume`` / ``watchdog`` events, and ``end`` (with the outcome)
last. Lines are written as they happen and fsynced at least every ``FSYNC_S`` seconds, so a
killed server loses at most that much; a torn last line is dropped on reading. Once a run's
sessions are published as a demos artifact, ``published.json`` names it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import queue
import secrets
import threading
import time
from pathlib import Path
from typing import IO, Any, NamedTuple

from midle_cli.artifacts import locks
from midle_cli.artifacts.pointers import fsync_path, write_pointer
from midle_cli.errors import ArtifactError, InvalidInputError

LIVE = "live"
"""The folder of a store that holds the server runs."""
RUN_LOCK, PUBLISHED = "run.lock", "published.json"
FSYNC_S = 0.5
"""Longest time a written line waits for its fsync (the issue asks for at least every second)."""


class LogWriter:
    """One session's log: ``append`` queues a record; a thread writes it at once and fsyncs within FSYNC_S seconds."""

    def __init__(self, path: Path, fsync_s: float = FSYNC_S):
        self.path, self.fsync_s = path, fsync_s
        self._fh: IO[str] = open(path, "x", encoding="utf-8")  # noqa: SIM115 - closed by the thread; 'x': never overwrite a log
        fsync_path(path.parent)
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name=f"log {path.name}", daemon=True)
        self._thread.start()

    def append(self, record: dict[str, Any]) -> None:
        """Queue one record (a JSON-able map); a write that failed before is raised here as an ArtifactError."""
        if self._error is not None:
            raise ArtifactError(f"cannot write the session log {self.path}: {self._error}; the session's later steps are not recorded")
        self._queue.put(record)

    def close(self) -> None:
        """Write what is queued, fsync and close (returns once the log is durable)."""
        self._queue.put(None)
        self._thread.join()

    def _run(self) -> None:
        last_sync, dirty = time.monotonic(), False
        while True:
            wait = None if not dirty else max(0.0, last_sync + self.fsync_s - time.monotonic())
            try:
                record = self._queue.get(timeout=wait)
            except queue.Empty:
                record = {}  # nothing new for a while: make what was written durable
            try:
                if record:
                    self._fh.write(json.dumps(record, separators=(",", ":")) + "\n")
                    self._fh.flush()  # in the page cache at once: a killed process loses nothing that was written
                    dirty = True
                if dirty and (record is None or not record or time.monotonic() - last_sync >= self.fsync_s):
                    os.fsync(self._fh.fileno())
                    last_sync, dirty = time.monotonic(), False
            except OSError as exc:
                self._error = exc
            if record is None:
                self._fh.close()
                return


class RunFolder:
    """A server run's folder, locked while the run serves."""

    def __init__(self, store_root: Path):
        root = store_root / LIVE
        try:
            root.mkdir(parents=True, exist_ok=True)
            self.path = root / f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{secrets.token_hex(3)}"
            self.path.mkdir()
            self._lock = locks.open_lock(self.path / RUN_LOCK)
        except OSError as exc:
            raise ArtifactError(f"cannot write session logs under {root}: {exc.strerror or exc}; fix: give a writable --store") from None
        fcntl.flock(self._lock, fcntl.LOCK_EX)
        self._count = 0

    def new_log(self) -> tuple[str, LogWriter]:
        """The id and log of the run's next session."""
        self._count += 1
        sid = f"{self.path.name}-s{self._count:03d}"
        try:
            return sid, LogWriter(self.path / f"{sid}.jsonl")
        except OSError as exc:
            raise ArtifactError(f"cannot create the session log in {self.path}: {exc.strerror or exc}; "
                                "fix: free space or a writable --store") from None

    def release(self) -> None:
        """End the run: its lock is let go, so recovery may publish it."""
        with contextlib.suppress(OSError):
            fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()


class SessionRecords(NamedTuple):
    """What one session log holds: its records in order, and how many torn lines at its end were dropped."""

    path: Path
    records: list[dict[str, Any]]
    torn: int


def read_session(path: Path) -> SessionRecords:
    """A session log's records; torn last lines (a killed write) are dropped, a bad line before a record is an InvalidInputError."""
    try:
        lines = path.read_bytes().split(b"\n")
    except OSError as exc:
        raise ArtifactError(f"cannot read the session log {path}: {exc.strerror or exc}") from None
    records: list[dict[str, Any]] = []
    bad: list[int] = []  # lines that are not records: only a torn tail (a killed write, a lost page) may hold them
    for i, line in enumerate(lines):
        try:
            record = json.loads(line) if line.strip() else None
        except ValueError:
            record = None
        if record is None:
            bad += [i] if line.strip() else []
            continue
        if bad or not isinstance(record, dict) or not isinstance(record.get("e"), str):
            where = bad[0] + 1 if bad else i + 1
            raise InvalidInputError(f"{path}: line {where} is not a session record, and records follow it: the log was changed "
                                    "after it was written; fix: restore it, or move it out of the run folder")
        records.append(record)
    torn = len(bad)
    if records and records[0]["e"] != "hello":  # no record at all: a session killed as it began, skipped
        raise InvalidInputError(f"{path}: the log does not start with the session's hello record")
    return SessionRecords(path, records, torn)


def session_logs(run: Path) -> list[Path]:
    """A run's session logs, in the order their sessions began."""
    return sorted(run.glob("*.jsonl"))


def published(run: Path) -> str | None:
    """The demos id a run was published as, or None."""
    try:
        return str(json.loads((run / PUBLISHED).read_text(encoding="utf-8"))["demos"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def mark_published(run: Path, demos_id: str) -> None:
    """Record that a run's sessions are in demos ``demos_id`` (written to a temporary file, fsynced, renamed)."""
    write_pointer(run / PUBLISHED, json.dumps({"demos": demos_id}) + "\n")


def ended_runs(store_root: Path) -> list[Path]:
    """Runs whose server is gone (their lock can be taken) and whose sessions are not yet published, oldest first."""
    root = store_root / LIVE
    out = []
    for run in sorted(p for p in root.glob("*") if p.is_dir()) if root.is_dir() else []:
        if published(run) is not None or not (run / RUN_LOCK).exists():
            continue
        with open(run / RUN_LOCK, "a+") as fh:
            if locks.try_lock(fh):
                out.append(run)
    return out
