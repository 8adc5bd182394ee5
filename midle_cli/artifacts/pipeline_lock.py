"""One pipeline at a time per store: ``<store>/.pipeline.lock``, held (flock) for a whole `midle pipeline` or `midle gc`.

The store's own lock serialises each publication; this one keeps two overlapping runs (two cron
firings, two `make run`) from interleaving their chains. The holder writes its pid and start time
into the file so that the one turned away can name it. The kernel drops the lock when its holder
dies, even by SIGKILL, so a killed run never leaves the store locked.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path

from midle_cli.artifacts import locks
from midle_cli.artifacts.pointers import read_pointer
from midle_cli.artifacts.store import unwritable
from midle_cli.errors import ArtifactError, LockTimeoutError

LOCK = ".pipeline.lock"


def _holder(path: Path) -> str:
    try:
        text = (read_pointer(path, "delete it") or "").strip()
    except ArtifactError:  # a symlink or FIFO in its place names no one
        return "another process"
    pid, _, since = text.partition(" ")
    return f"pid {pid}, running since {since}" if pid else "another process"


@contextlib.contextmanager
def pipeline_lock(root: Path, wait: float, what: str = "midle pipeline") -> Iterator[None]:
    """Hold the store's pipeline lock, waiting up to ``wait`` seconds; else a LockTimeoutError (exit 4) naming the holder."""
    path = root / LOCK
    try:
        lock_file = locks.open_lock(path)  # closed by the with below
    except OSError as exc:
        raise unwritable(root, exc) from None
    with lock_file as fh:
        if not locks.wait_lock(fh, wait, 0.1):
            raise LockTimeoutError(f"store {root} is busy: another `midle pipeline` or `midle gc` ({_holder(path)}) "
                                   f"holds {path}; {what} waited {wait:g} s; "
                                   "fix: let it finish, or give --wait SECONDS")
        try:
            holder = f"{os.getpid()} {datetime.now(timezone.utc).isoformat(timespec='seconds').replace('+00:00', 'Z')}\n"
            with contextlib.suppress(OSError):  # the holder's name only helps a message: a full disk must not stop a gc that frees it
                os.ftruncate(fh.fileno(), 0)
                os.write(fh.fileno(), holder.encode())  # unbuffered, so closing the file has nothing left to fail on
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
