"""Tags: names people give artifacts (``midle tag best-g1 3f9a``), usable wherever an artifact reference is.

A tag is a one-line file ``<store>/tags/<name>`` holding ``<kind> <id>``, written like ``latest``:
to a temporary file, fsynced, renamed into place under the store's lock, so a reader sees the old
target or the new one, never half a file. A tag name holds at least one character that is not
a lower-case hex digit, so it can never be read as an id prefix; ``latest`` is reserved. gc keeps
every tagged artifact with its whole lineage.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

from midle_cli.artifacts.pointers import fsync_path, read_pointer, write_pointer
from midle_cli.artifacts.store import ID, KINDS, LATEST, Artifact, Store, unwritable
from midle_cli.errors import ArtifactError, UsageError, escape

TAGS = "tags"
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
HEX = re.compile(r"[0-9a-f]+")


class Tag(NamedTuple):
    """A tag and the artifact it names."""

    name: str
    kind: str
    id: str


def folder(store: Store) -> Path:
    """The folder of a store's tags."""
    return store.root / TAGS


def check_name(name: str) -> str:
    """A valid tag name, or a usage error saying what a tag name may hold."""
    if not NAME.fullmatch(name) or HEX.fullmatch(name) or name == LATEST:
        raise UsageError(f"tag name {name!r} is not allowed: a tag is 1-64 letters, digits, '.', '_' or '-', starting with a letter "
                         "or digit, with at least one character that is not a hex digit (so it is never an id prefix), "
                         "and not 'latest'; fix: e.g. best-g1")
    return name


def is_tag_name(ref: str) -> bool:
    """Whether ``ref`` is shaped like a tag name (and therefore never an id prefix)."""
    return bool(NAME.fullmatch(ref)) and not HEX.fullmatch(ref) and ref != LATEST


def read(store: Store, name: str) -> Tag | None:
    """The tag ``name``, or None when the store has none by that name; an unreadable tag file is an ArtifactError."""
    path = folder(store) / name
    remedy = f"`midle untag {name}` and tag again"
    text = read_pointer(path, remedy)
    if text is None:
        return None
    parts = text.split()
    if len(parts) != 2 or parts[0] not in KINDS or not ID.fullmatch(parts[1]):
        raise ArtifactError(f"tag file {path} should hold '<kind> <16-hex-digit id>', got {escape(text.strip())}; fix: {remedy}")
    return Tag(name, parts[0], parts[1])


def names(store: Store) -> list[str]:
    """The names of every entry in the tags folder shaped like a tag, whatever the entry is (read each with ``read``)."""
    root = folder(store)
    try:
        return sorted(p.name for p in root.iterdir() if is_tag_name(p.name)) if root.is_dir() else []
    except OSError as exc:
        raise ArtifactError(f"{root} cannot be listed ({exc.strerror or exc}); fix: make it readable") from None


def all_tags(store: Store, problems: list[str] | None = None) -> list[Tag]:
    """Every readable tag of the store, by name; a tag that cannot be read is skipped, its problem added to ``problems``."""
    found = []
    for name in names(store):
        try:
            tag = read(store, name)
        except ArtifactError as exc:
            if problems is not None:
                problems.append(str(exc))
            continue
        if tag is not None:
            found.append(tag)
    return found


def problems(store: Store, kind: str | None = None) -> list[str]:
    """One message per tag that cannot be read, or that names an artifact (of ``kind``, when given) not in the store."""
    found: list[str] = []
    for tag in all_tags(store, found):
        try:
            if (kind is None or tag.kind == kind) and not store.has(tag.kind, tag.id):
                found.append(f"tag '{tag.name}' names {tag.kind} {tag.id}, which is not in the store; fix: `midle untag {tag.name}`")
        except ArtifactError as exc:
            found.append(str(exc))
    return found


def by_artifact(store: Store) -> dict[tuple[str, str], list[str]]:
    """{(kind, id): [tag names]} for every tagged artifact."""
    out: dict[tuple[str, str], list[str]] = {}
    for tag in all_tags(store):
        out.setdefault((tag.kind, tag.id), []).append(tag.name)
    return out


def resolve(store: Store, name: str, kind: str | None) -> Artifact:
    """The artifact a tag names, checked to be of ``kind`` (when given) and present in the store."""
    tag = read(store, name)
    if tag is None:
        known = ", ".join(t.name for t in all_tags(store)[:8]) or "none"
        raise ArtifactError(f"no artifact or tag matches '{name}' in store {store.root} (tags: {known}); "
                            "fix: `midle ls` lists artifacts and their tags")
    if kind is not None and tag.kind != kind:
        raise ArtifactError(f"tag '{name}' names a {tag.kind} artifact ({tag.id}), not a {kind} artifact; fix: give a {kind} artifact")
    found = store.find(tag.kind, tag.id)
    if found is None:
        raise ArtifactError(f"tag '{name}' names {tag.kind} {tag.id}, which is not in the store (deleted by hand?); "
                            f"fix: `midle untag {name}`, or rebuild the artifact")
    return found


def write(store: Store, name: str, art: Artifact, force: bool = False) -> Tag | None:
    """Point tag ``name`` at an artifact (atomically, under the store's lock); returns the tag it replaced, if any.

    Moving an existing tag to another artifact needs ``force``: nothing is silently overwritten.
    """
    check_name(name)
    with store.lock():
        own = store.kind_dir(art.kind) / art.id
        if not own.is_dir() and own.absolute() != art.path.absolute():
            raise ArtifactError(f"{art.path} is {art.kind} {art.id}, which store {store.root} does not hold (a folder of another store?); "
                                f"a tag names an artifact of its own store; nothing was tagged; fix: copy the folder to {own} first, "
                                "or tag it in the store it came from (--store)")
        if not own.is_dir():
            raise ArtifactError(f"{art.kind} {art.id} is no longer in store {store.root} (removed by `midle gc`?); nothing was tagged")
        old = read(store, name)
        if old is not None and (old.kind, old.id) != (art.kind, art.id) and not force:
            raise UsageError(f"tag '{name}' already names {old.kind} {old.id}; fix: add --force to move it to {art.kind} {art.id}, "
                             f"or choose another name")
        root = folder(store)
        try:
            root.mkdir(exist_ok=True)
            write_pointer(root / name, f"{art.kind} {art.id}\n")
        except OSError as exc:
            raise unwritable(store.root, exc) from None
    return old


def remove(store: Store, name: str) -> Tag | None:
    """Delete tag ``name`` (under the store's lock); the artifact stays. Returns the tag, None for one that could not be read.

    An unknown tag is an ArtifactError; a broken one (unreadable, a symlink, a FIFO, bad content) is removed all the same.
    """
    check_name(name)
    with store.lock():
        try:
            old = read(store, name)
        except ArtifactError:
            old = None
        if old is None and not os.path.lexists(folder(store) / name):
            raise ArtifactError(f"no tag '{name}' in store {store.root}; fix: `midle ls` shows the tags")
        try:
            os.unlink(folder(store) / name)
            fsync_path(folder(store))
        except OSError as exc:
            raise unwritable(store.root, exc) from None
    return old
