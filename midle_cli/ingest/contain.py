"""Containment of what ingest reads: the files under an input folder, and paths named inside recordings.

A dataset folder, a recording's ``models/`` folder and ``--assets DIR`` are the only places an
ingest reads from (besides the files given on the command line). A symlink in a dataset that
points out of it, or a path inside a recording (``model_file``, an MJCF ``file=``) that leaves
the folder it is looked up in, is refused with the names of every such path, before anything
is read.
"""

from __future__ import annotations

import os
from pathlib import Path

from midle_cli.errors import InvalidInputError


def inside(path: Path, root: Path) -> bool:
    """Whether ``path``, with every symlink resolved, lies in ``root`` (also resolved)."""
    try:
        return path.resolve(strict=False).is_relative_to(root.resolve(strict=False))
    except (OSError, RuntimeError):  # a symlink loop resolves nowhere
        return False


def _unlisted(exc: OSError) -> None:
    """A folder of the input that cannot be listed is an error, not a folder without files."""
    raise InvalidInputError(f"{exc.filename}: the folder cannot be listed ({exc.strerror or exc}); fix: make it readable") from None


def folder_files(folder: Path) -> list[Path]:
    """The non-hidden files under ``folder`` (sorted); symlinks leaving it are an InvalidInputError naming them all.

    Symlinked folders inside ``folder`` are not entered (their target is walked where it lies);
    a symlink to a file inside the folder is kept.
    """
    root = folder.resolve()
    files: list[Path] = []
    leaving: list[str] = []
    special: list[str] = []  # FIFOs, sockets, devices: never opened (a FIFO blocks), never skipped unsaid
    for dirpath, dirnames, filenames in os.walk(folder, onerror=_unlisted, followlinks=False):
        here = Path(dirpath)
        for name in list(dirnames):
            if (here / name).is_symlink():
                dirnames.remove(name)
                if not inside(here / name, root):
                    leaving.append(str(here / name))
        for name in filenames:
            path = here / name
            if path.is_symlink() and not inside(path, root):
                leaving.append(str(path))
            elif not name.startswith(".") and path.is_file():
                files.append(path)
            elif not name.startswith(".") and path.exists():
                special.append(str(path))
    if leaving:
        raise InvalidInputError(
            f"{folder}: {len(leaving)} symlink(s) point outside the dataset folder: {_listed(leaving)}; nothing was read; "
            "fix: replace them with the files themselves, or remove them"
        )
    if special:
        raise InvalidInputError(f"{folder}: {len(special)} entr{'y is' if len(special) == 1 else 'ies are'} not a regular file "
                                f"(a FIFO, socket or device): {_listed(special)}; nothing was read; fix: remove them from the folder, "
                                "or give the log files themselves")
    return sorted(files)


def _listed(paths: list[str]) -> str:
    """The first five paths, sorted, and how many more."""
    return ", ".join(sorted(paths)[:5]) + (f" (and {len(paths) - 5} more)" if len(paths) > 5 else "")


def safe_join(root: Path, relative: str) -> Path | None:
    """``root / relative`` when ``relative`` is a relative path that stays in ``root`` (symlinks resolved), else None."""
    rel = Path(relative.replace("\\", "/"))
    if rel.is_absolute() or not rel.parts:
        return None
    candidate = root / rel
    return candidate if inside(candidate, root) else None
