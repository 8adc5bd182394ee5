"""Advisory locks that tell live processes from dead ones without PIDs, and the atomic swap of two folders.

Stores are shared across containers and hosts, where a PID names nothing: liveness is a lock that
the kernel drops when its holder dies (even by SIGKILL).

- A build folder ``<store>/.tmp/<name>`` is live while some process holds ``<store>/.tmp/<name>.lock``
  exclusively; a cleaner that can take that lock knows the builder is gone.
- A running stage holds ``<store>/.locks/<kind>-<id>.lock`` shared for each input artifact; gc
  removes an artifact only when it can take that lock exclusively, so a stage's inputs outlive it.

Both are taken under the store's publication lock, so a cleaner or gc never sees a lock file in
the instant between its creation and its locking.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import time
from pathlib import Path
from typing import IO

LOCKS = ".locks"
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def open_lock(path: Path) -> IO[str]:
    """The lock file at ``path``, created if missing (its folder too)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return open(path, "a+")  # noqa: SIM115 - the caller keeps it open as long as it holds the lock


def try_lock(fh: IO[str], shared: bool = False) -> bool:
    """Take the lock without waiting; False when another open file holds a conflicting one."""
    try:
        fcntl.flock(fh, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def wait_lock(fh: IO[str], seconds: float, poll: float) -> bool:
    """Take the lock exclusively, trying every ``poll`` seconds for ``seconds`` at most; False when it is still held."""
    deadline = time.monotonic() + seconds
    while not try_lock(fh):
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)
    return True


def input_lock_path(root: Path, kind: str, id: str) -> Path:
    """The lock file a stage holds shared while it reads artifact ``kind/id``."""
    return root / LOCKS / f"{kind}-{id}.lock"


def in_use(root: Path, kind: str, id: str) -> bool:
    """Whether a running process holds artifact ``kind/id`` as an input (its lock cannot be taken exclusively)."""
    path = input_lock_path(root, kind, id)
    try:
        fh = open(path)  # noqa: SIM115 - read-only: a read-only store (gc --dry-run) can be asked too; flock needs no write access
    except FileNotFoundError:
        return False
    except OSError:  # a lock that cannot be opened cannot be proven free: keep what it guards
        return True
    with fh:
        if not try_lock(fh):
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
    return False


def exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2); False where the system or file system cannot."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(b))
