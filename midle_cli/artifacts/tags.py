"""Tags: names people give artifacts (``midle tag best-g1 3f9a``), usable wherever an artifact reference is.

A tag is a one-line file ``<store>/tags/<name>`` holding ``<kind> <id>``, written like ``latest``:
to a temporary file, fsynced, renamed into place under the store's lock, so a reader sees the old
target or the new one, never half a file. A tag name holds at least one character that is not
a lower-case hex digit, so it can never be read as an id prefix; ``latest`` is reserved. gc keeps
every tagged artifact with its whole lineage.
"""

from __future__ import annotations

import os

from midle_cli.artifacts.pointers import TAGS, Tag, all_tags, check_tag_name, fsync_path, read_tag, write_pointer
from midle_cli.artifacts.store import Artifact, Store, unwritable
from midle_cli.errors import ArtifactError, UsageError


def problems(store: Store, kind: str | None = None) -> list[str]:
    """One message per tag that cannot be read, or that names an artifact (of ``kind``, when given) not in the store."""
    found: list[str] = []
    for tag in all_tags(store.root, found):
        try:
            if (kind is None or tag.kind == kind) and not store.has(tag.kind, tag.id):
                found.append(f"tag '{tag.name}' names {tag.kind} {tag.id}, which is not in the store; fix: `midle untag {tag.name}`")
        except ArtifactError as exc:
            found.append(str(exc))
    return found


def by_artifact(store: Store) -> dict[tuple[str, str], list[str]]:
    """{(kind, id): [tag names]} for every tagged artifact."""
    out: dict[tuple[str, str], list[str]] = {}
    for tag in all_tags(store.root):
        out.setdefault((tag.kind, tag.id), []).append(tag.name)
    return out


def write(store: Store, name: str, art: Artifact, force: bool = False) -> Tag | None:
    """Point tag ``name`` at an artifact (atomically, under the store's lock); returns the tag it replaced, if any.

    Moving an existing tag to another artifact needs ``force``: nothing is silently overwritten.
    """
    check_tag_name(name)
    with store.lock():
        own = store.kind_dir(art.kind) / art.id
        if not own.is_dir() and own.absolute() != art.path.absolute():
            raise ArtifactError(f"{art.path} is {art.kind} {art.id}, which store {store.root} does not hold (a folder of another store?); "
                                f"a tag names an artifact of its own store; nothing was tagged; fix: copy the folder to {own} first, "
                                "or tag it in the store it came from (--store)")
        if not own.is_dir():
            raise ArtifactError(f"{art.kind} {art.id} is no longer in store {store.root} (removed by `midle gc`?); nothing was tagged")
        old = read_tag(store.root, name)
        if old is not None and (old.kind, old.id) != (art.kind, art.id) and not force:
            raise UsageError(f"tag '{name}' already names {old.kind} {old.id}; fix: add --force to move it to {art.kind} {art.id}, "
                             f"or choose another name")
        root = store.root / TAGS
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
    check_tag_name(name)
    folder = store.root / TAGS
    with store.lock():
        try:
            old = read_tag(store.root, name)
        except ArtifactError:
            old = None
        if old is None and not os.path.lexists(folder / name):
            raise ArtifactError(f"no tag '{name}' in store {store.root}; fix: `midle ls` shows the tags")
        try:
            os.unlink(folder / name)
            fsync_path(folder)
        except OSError as exc:
            raise unwritable(store.root, exc) from None
    return old
