"""Pointer files: ``<kind>/latest`` and ``tags/NAME``, one short line each, written atomically and read as what they are.

A pointer is written to a sibling, fsynced and renamed over, so a reader sees the old or the new
text, never half. It is read never through a symlink and never from a FIFO or device: stores are
shared, and a pointer replaced by a link to ``/dev/zero``, a FIFO or a file outside the store must
neither exhaust memory, hang, nor show what that file holds.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from midle_cli.errors import ArtifactError, escape

POINTER_BYTES = 256  # the most a pointer file is read for: "<kind> <id>" takes under 32


def fsync_path(path: Path) -> None:
    """Flush a file's or a folder's entry to the disk (a folder: so a rename into it survives a crash)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _file_type(mode: int) -> str:
    """What a non-regular file is, in a word for a message."""
    kinds = ((stat.S_ISLNK, "a symlink"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISDIR, "a folder"), (stat.S_ISSOCK, "a socket"),
             (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device"))
    return next((word for test, word in kinds if test(mode)), "not a regular file")


def read_pointer(path: Path, remedy: str) -> str | None:
    """The text of a pointer file (``<kind>/latest``, a tag), or None when there is none.

    Read as what it is, never through a symlink: a symlink, FIFO, device or folder is refused
    without being opened, at most POINTER_BYTES are read, and what a bad file holds is echoed as a
    short escaped prefix. Anything but a short regular file is an ArtifactError whose fix is ``remedy``.
    """
    try:
        mode = os.lstat(path).st_mode
        if not stat.S_ISREG(mode):
            raise ArtifactError(f"{path} is {_file_type(mode)}, not a plain pointer file; nothing was read from it; fix: {remedy}")
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except (FileNotFoundError, NotADirectoryError):  # no store yet, or a file where its folder would be
        return None
    except OSError as exc:
        raise ArtifactError(f"{path} cannot be read ({exc.strerror or exc}); fix: make it readable, or {remedy}") from None
    try:
        opened = os.fstat(fd)  # what was opened, should the path have been swapped since the lstat
        mode = opened.st_mode
        data = os.read(fd, POINTER_BYTES + 1) if stat.S_ISREG(mode) else b""
    except OSError as exc:
        raise ArtifactError(f"{path} cannot be read ({exc.strerror or exc}); fix: make it readable, or {remedy}") from None
    finally:
        os.close(fd)
    if not stat.S_ISREG(mode):
        raise ArtifactError(f"{path} is {_file_type(mode)}, not a plain pointer file; nothing was read from it; fix: {remedy}")
    text = data.decode("utf-8", errors="replace")
    if len(data) > POINTER_BYTES:
        raise ArtifactError(f"{path} holds {opened.st_size} bytes, more than the {POINTER_BYTES} of a pointer file, starting "
                            f"{escape(text.strip(), 40)}; fix: {remedy}")
    return text


def write_pointer(path: Path, text: str) -> None:
    """Replace a small file (``latest``, a tag) atomically: write a sibling, fsync it, rename it over, fsync the folder.

    Raises OSError for the caller to name the store.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)
