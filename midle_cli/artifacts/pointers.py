"""Pointer files: ``<kind>/latest`` and ``tags/NAME``, one short line each, written atomically and read as what they are.

A pointer is written to a sibling, fsynced and renamed over, so a reader sees the old or the new
text, never half. It is read never through a symlink and never from a FIFO or device: stores are
shared, and a pointer replaced by a link to ``/dev/zero``, a FIFO or a file outside the store must
neither exhaust memory, hang, nor show what that file holds.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import NamedTuple

from midle_cli.errors import ArtifactError, UsageError, escape

POINTER_BYTES = 256  # the most a pointer file is read for: "<kind> <id>" takes under 32
KINDS = ("demos", "model", "policy", "evaluation", "report", "predictions", "paper")
LATEST = "latest"
ID = re.compile(r"[0-9a-f]{16}")
TAGS = "tags"
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
HEX = re.compile(r"[0-9a-f]+")


class Tag(NamedTuple):
    """A tag and the artifact it names."""

    name: str
    kind: str
    id: str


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


def check_tag_name(name: str) -> str:
    """A valid tag name, or a usage error saying what a tag name may hold."""
    if not NAME.fullmatch(name) or HEX.fullmatch(name) or name == LATEST:
        raise UsageError(f"tag name {name!r} is not allowed: a tag is 1-64 letters, digits, '.', '_' or '-', starting with a letter "
                         "or digit, with at least one character that is not a hex digit (so it is never an id prefix), "
                         "and not 'latest'; fix: e.g. best-g1")
    return name


def is_tag_name(ref: str) -> bool:
    """Whether ``ref`` is shaped like a tag name (and therefore never an id prefix)."""
    return bool(NAME.fullmatch(ref)) and not HEX.fullmatch(ref) and ref != LATEST


def read_tag(root: Path, name: str) -> Tag | None:
    """The tag ``name`` of the store at ``root``, or None when it has none by that name; an unreadable tag file is an ArtifactError."""
    path = root / TAGS / name
    remedy = f"`midle untag {name}` and tag again"
    text = read_pointer(path, remedy)
    if text is None:
        return None
    parts = text.split()
    if len(parts) != 2 or parts[0] not in KINDS or not ID.fullmatch(parts[1]):
        raise ArtifactError(f"tag file {path} should hold '<kind> <16-hex-digit id>', got {escape(text.strip())}; fix: {remedy}")
    return Tag(name, parts[0], parts[1])


def tag_names(root: Path) -> list[str]:
    """The names of every entry in the store's tags folder shaped like a tag, whatever the entry is (read each with ``read_tag``)."""
    folder = root / TAGS
    try:
        return sorted(p.name for p in folder.iterdir() if is_tag_name(p.name)) if folder.is_dir() else []
    except OSError as exc:
        raise ArtifactError(f"{folder} cannot be listed ({exc.strerror or exc}); fix: make it readable") from None


def all_tags(root: Path, problems: list[str] | None = None) -> list[Tag]:
    """Every readable tag of the store at ``root``, by name; one that cannot be read is skipped, its problem added to ``problems``."""
    found = []
    for name in tag_names(root):
        try:
            tag = read_tag(root, name)
        except ArtifactError as exc:
            if problems is not None:
                problems.append(str(exc))
            continue
        if tag is not None:
            found.append(tag)
    return found
