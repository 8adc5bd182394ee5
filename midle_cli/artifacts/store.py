"""The artifact store: a folder of ``<kind>/<id>/`` artifacts with atomic publication.

Layout::

    <store>/<kind>/<id>/...        an artifact (its files and manifest.json)
    <store>/<kind>/latest          the id of the newest artifact of that kind
    <store>/.tmp/                  artifacts being built (each with a ``.lock`` its builder holds); never read
    <store>/.locks/                one lock file per artifact that running stages read (held shared)
    <store>/.lock                  serialises publication (flock)

An artifact is built in ``.tmp/``, every file fsynced, the manifest written last, then the
folder is renamed into place under the lock (a ``--force`` republish swaps the two folders in
one step), so a reader sees either the old or the new complete artifact, and a run killed at any
moment leaves only a stale ``.tmp`` entry that the next writer removes once no process holds its lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple

from midle_cli.artifacts import locks
from midle_cli.artifacts import manifest as mf
from midle_cli.artifacts.pointers import ID, KINDS, LATEST, all_tags, fsync_path, is_tag_name, read_pointer, read_tag, write_pointer
from midle_cli.errors import ArtifactError, LockTimeoutError, UsageError, escape

TMP = ".tmp"
LOCK = ".lock"
FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)  # a write refused by the disk, not by the code
# torch's zip writer reports a short write in these words (the last when a write stopped part way)
TORCH_WRITE_FAILED = ("file write failed", "failed writing file", "unexpected pos")
FULL_BYTES = 1 << 20  # free space under which a failed write is taken for a full disk
REPLACED = "replaced-"  # an artifact moved aside by a --force republish that could not swap atomically


class Artifact(NamedTuple):
    """A published artifact."""

    kind: str
    id: str
    path: Path
    manifest: dict[str, Any]
    """The manifest as read (for `midle show` and --json); code reads ``record``."""

    @property
    def record(self) -> mf.Manifest:
        """The manifest, typed."""
        return mf.Manifest.from_json(self.manifest)


def age(art: Artifact) -> tuple[str, str]:
    """The order artifacts were published in: creation time, then id (to order those of the same second)."""
    return art.record.created, art.id


def is_artifact_folder(path: Path) -> bool:
    """Whether ``path`` is a folder holding a manifest; one the system cannot look up (a name too long, no permission) is not."""
    try:
        return path.is_dir() and (path / mf.MANIFEST).exists()
    except OSError:
        return False


def _full(folder: Path) -> bool:
    """Whether the file system holding ``folder`` has (next to) no space left for an unprivileged writer."""
    try:
        st = os.statvfs(folder.parent)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < FULL_BYTES


def unwritable(root: Path, exc: OSError) -> ArtifactError:
    """The error for a store that cannot be created or written (read-only, no permission, a file in the way; exit 4)."""
    where = exc.filename if exc.filename is not None else root
    remedy = {errno.ENOSPC: "free space on its disk", errno.EDQUOT: "free space within your disk quota",
              errno.EFBIG: "free space on a file system that takes larger files", errno.EROFS: "mount this one writable",
              errno.ENAMETOOLONG: "use a shorter path", errno.ENOTDIR: "move the file that stands in its way"}
    return ArtifactError(
        f"cannot write to store {root}: {where}: {exc.strerror or exc}; nothing was published; "
        f"fix: give a writable folder with --store or MIDLE_STORE, or {remedy.get(exc.errno or 0, 'make this one writable')}"
    )


class Store:
    """A store rooted at a folder; created on first publication."""

    def __init__(self, root: Path | str, lock_timeout: float = 120.0):
        self.root = Path(root)
        self.lock_timeout = lock_timeout
        self._held: dict[str, IO[str]] = {}
        self._digests: dict[str, str] = {}  # content digest of each artifact resolved, by kind/id (folders given by path too)
        try:
            is_file = self.root.exists() and not self.root.is_dir()
        except OSError as exc:  # a name too long, a parent that cannot be searched
            raise UsageError(f"store path {escape(str(self.root), 120)} cannot be looked up ({exc.strerror or exc}); "
                             "fix: give a folder with --store or MIDLE_STORE") from None
        if is_file:
            raise UsageError(f"store path {self.root} is a file, not a folder; fix: give a folder with --store or MIDLE_STORE")

    # ---- lookup ---------------------------------------------------------------------
    def kind_dir(self, kind: str) -> Path:
        """The folder of one artifact kind."""
        if kind not in KINDS:
            raise UsageError(f"unknown artifact kind '{kind}'; valid kinds: {', '.join(KINDS)}")
        return self.root / kind

    def latest_id(self, kind: str) -> str | None:
        """The id named by ``<kind>/latest``, or None when there is none; anything but a bare id is an ArtifactError."""
        path = self.kind_dir(kind) / LATEST
        remedy = f"delete it, or re-run the stage that makes a {kind}"
        found = read_pointer(path, remedy)
        text = (found or "").strip()
        if text and not ID.fullmatch(text):
            raise ArtifactError(f"{path} holds {escape(text)}, not the bare id of a {kind} artifact (16 hex digits); fix: {remedy}")
        return text or None

    def broken_latest(self, kind: str, id: str) -> str:
        """The message for a ``<kind>/latest`` that names an artifact not in the store."""
        return (f"{self.kind_dir(kind) / LATEST} names {kind} {id}, which is not in the store (deleted by hand?); "
                f"fix: re-run the stage that makes a {kind}, or give an id (`midle ls --kind {kind}` lists them)")

    def ids(self, kind: str) -> list[str]:
        """Ids of the published artifacts of a kind, sorted."""
        folder = self.kind_dir(kind)
        if not folder.is_dir():
            return []
        try:
            return sorted(p.name for p in folder.iterdir() if ID.fullmatch(p.name) and p.is_dir() and not p.is_symlink())
        except OSError as exc:
            raise ArtifactError(f"{folder} cannot be listed ({exc.strerror or exc}); fix: make it readable") from None

    def has(self, kind: str, id: str) -> bool:
        """Whether the store holds a folder for artifact ``kind/id`` (its manifest unread); a folder it cannot search is an ArtifactError."""
        path = self.kind_dir(kind) / id
        try:
            return bool(ID.fullmatch(id)) and path.is_dir() and not path.is_symlink()
        except OSError as exc:  # a kind folder that can be listed but not searched
            raise ArtifactError(f"{path} cannot be read ({exc.strerror or exc}); fix: make {path.parent} readable") from None

    def find(self, kind: str, id: str) -> Artifact | None:
        """The artifact with exactly this id, or None; its manifest is checked."""
        if not self.has(kind, id):
            return None
        path = self.kind_dir(kind) / id
        return Artifact(kind, id, path, mf.read(path))

    def resolve(self, kind: str, ref: str | None = None) -> Artifact:
        """An artifact named by None/'latest', an id, a unique id prefix, a tag or a folder path (checked); '' is a UsageError.

        An artifact of this store is held as an input (see ``hold``) until ``release``.
        """
        for _ in range(3):  # 'latest' may move on, and gc remove what it named, between reading it and holding it
            art = self._lookup(kind, ref)
            if self.hold(art):
                self._digests[f"{kind}/{art.id}"] = mf.content_digest(art.manifest)
                return art
            if ref not in (None, LATEST):
                break
        raise ArtifactError(f"{kind} {art.id} was removed from store {self.root} (by `midle gc`?) while it was being opened; "
                            f"fix: re-run, or give another {kind} (`midle ls --kind {kind}` lists them)")

    def _lookup(self, kind: str, ref: str | None) -> Artifact:
        if ref is not None and not ref.strip():
            raise UsageError(f"an empty {kind} reference matches every {kind} artifact; "
                             f"fix: give an id, a unique id prefix, a folder or 'latest' (`midle ls --kind {kind}` lists them)")
        if ref is None or ref == LATEST:
            latest = self.latest_id(kind)
            if latest is None:
                raise ArtifactError(f"no {kind} artifact in store {self.root}; fix: run the stage that makes one, or give --store")
            found = self.find(kind, latest)
            if found is None:
                raise ArtifactError(self.broken_latest(kind, latest))
            return found
        path = Path(ref)
        if os.sep in ref or is_artifact_folder(path):
            return self._from_path(kind, path)
        if is_tag_name(ref):  # a tag name is never an id prefix (it holds a non-hex character)
            return self.tagged(ref, kind)
        matches = [i for i in self.ids(kind) if i.startswith(ref)]
        if not matches:
            others = [k for k in KINDS if k != kind and any(i.startswith(ref) for i in self.ids(k))]
            if len(others) == 1:
                raise ArtifactError(f"'{ref}' is a {others[0]} artifact, not a {kind} artifact; fix: give a {kind} artifact "
                                    f"(`midle ls --kind {kind}` lists them)")
            raise ArtifactError(f"no {kind} artifact matches '{ref}' in store {self.root}; fix: `midle ls --kind {kind}` lists them")
        if len(matches) > 1:
            shown = ", ".join(matches[:4])
            raise ArtifactError(f"'{ref}' matches {len(matches)} {kind} artifacts ({shown}); fix: give more characters of the id")
        found = self.find(kind, matches[0])
        if found is None:
            raise ArtifactError(f"{kind} {matches[0]} was removed from store {self.root} while it was being opened; fix: re-run")
        return found

    def tagged(self, name: str, kind: str | None) -> Artifact:
        """The artifact tag ``name`` names, checked to be of ``kind`` (when given) and present in the store."""
        tag = read_tag(self.root, name)
        if tag is None:
            known = ", ".join(t.name for t in all_tags(self.root)[:8]) or "none"
            raise ArtifactError(f"no artifact or tag matches '{name}' in store {self.root} (tags: {known}); "
                                "fix: `midle ls` lists artifacts and their tags")
        if kind is not None and tag.kind != kind:
            raise ArtifactError(f"tag '{name}' names a {tag.kind} artifact ({tag.id}), not a {kind} artifact; fix: give a {kind} artifact")
        found = self.find(tag.kind, tag.id)
        if found is None:
            raise ArtifactError(f"tag '{name}' names {tag.kind} {tag.id}, which is not in the store (deleted by hand?); "
                                f"fix: `midle untag {name}`, or rebuild the artifact")
        return found

    def input_record(self, kind: str, id: str, role: str) -> dict[str, str]:
        """The manifest record of an input: kind, id, role and content digest (of the copy resolved, else the store's)."""
        digest = self._digests.get(f"{kind}/{id}")
        if digest is None:
            found = self.find(kind, id)
            if found is None:
                raise ArtifactError(f"input {kind} {id} is not in store {self.root}; fix: give it by path, or re-run the stage that makes it")
            digest = mf.content_digest(found.manifest)
        return {"kind": kind, "id": id, "role": role, "digest": digest}

    def hold(self, art: Artifact) -> bool:
        """Hold an artifact of this store shared, so gc keeps it (and its lineage) until ``release``; False when it is gone.

        Taken under the store's lock, where gc removes artifacts, so it cannot vanish between the check and the lock.
        A folder outside the store, or a store this process cannot write (where it cannot make a lock), is not held.
        """
        key = f"{art.kind}/{art.id}"
        in_store = art.path.resolve() == (self.kind_dir(art.kind) / art.id).resolve()
        if key in self._held or not in_store or not os.access(self.root, os.W_OK):
            return True
        with self.lock():
            if not art.path.is_dir():
                return False
            try:
                fh = locks.open_lock(locks.input_lock_path(self.root, art.kind, art.id))
            except OSError as exc:
                raise unwritable(self.root, exc) from None
            fcntl.flock(fh, fcntl.LOCK_SH)  # gc takes this lock only for an instant, and only under the store lock we hold
            self._held[key] = fh
        return True

    def release(self, keep: set[str] | frozenset[str] = frozenset()) -> None:
        """Let go of the artifacts held as inputs (all but those in ``keep``, as ``kind/id``)."""
        for key in [k for k in self._held if k not in keep]:
            self._held.pop(key).close()

    @contextlib.contextmanager
    def holding(self) -> Iterator[None]:
        """Release, on leaving, whatever was held as input inside the block (a stage's whole run)."""
        before = set(self._held)
        try:
            yield
        finally:
            self.release(keep=before)

    def _from_path(self, kind: str, path: Path) -> Artifact:
        if not is_artifact_folder(path):
            raise ArtifactError(f"{path} is not an artifact folder (no {mf.MANIFEST}); fix: give an id or an artifact folder")
        manifest = mf.read(path)
        if manifest["kind"] != kind:
            raise ArtifactError(f"{path} is a {manifest['kind']} artifact, expected {kind}; fix: give a {kind} artifact")
        id = manifest["id"]
        own = self.kind_dir(kind) / id
        if own.is_dir() and own.resolve() != path.resolve():
            theirs = self.find(kind, id)
            if theirs is not None and mf.content_digest(theirs.manifest) != mf.content_digest(manifest):
                raise ArtifactError(f"{path} claims to be {kind} {id}, but its files differ from {own}; one of them was altered: "
                                    f"fix: use the store's copy (give the id), or rebuild it with --force")
        return Artifact(kind, id, path, manifest)

    def load(self, kind: str, ref: str | None = None) -> Artifact:
        """Resolve and verify every file's hash; raise ArtifactError naming the first bad file."""
        art = self.resolve(kind, ref)
        problems = self.verify(art, check_lineage=False)
        if problems:
            raise ArtifactError(problems[0])
        return art

    # ---- queries --------------------------------------------------------------------
    # Each question code asks of a store's artifacts, answered once here; a query by tag belongs beside these.
    def artifacts(self, kind: str) -> list[Artifact]:
        """Every published artifact of a kind, oldest first (by ``age``)."""
        found = (self.find(kind, id) for id in self.ids(kind))
        return sorted((a for a in found if a is not None), key=age)

    def newest(self, kind: str, where: Callable[[Artifact], bool] | None = None) -> Artifact | None:
        """The most recently published artifact of a kind (among those ``where`` accepts), or None."""
        return next((a for a in reversed(self.artifacts(kind)) if where is None or where(a)), None)

    def made_from(self, kind: str, input_id: str, role: str | None = None) -> list[Artifact]:
        """The artifacts of a kind that have ``input_id`` among their inputs (in that role, if given), newest first."""
        return [a for a in reversed(self.artifacts(kind)) if input_id in a.record.input_ids(role=role)]

    # ---- checking -------------------------------------------------------------------
    def verify(self, art: Artifact, check_lineage: bool = True) -> list[str]:
        """Problems of an artifact: files missing, changed, unlisted or symlinked, inputs missing or changed."""
        problems = []
        if art.manifest["kind"] != art.kind or (art.path.parent.name == art.kind and art.manifest["id"] != art.path.name):
            problems.append(f"{art.path / mf.MANIFEST} names {art.manifest['kind']}/{art.manifest['id']}, not its folder")
        problems += mf.check_files(art.path, art.manifest)
        if check_lineage:
            for inp in art.manifest["inputs"]:
                try:
                    found = self.find(inp["kind"], inp["id"])
                except ArtifactError as exc:
                    problems.append(f"input {inp['kind']}/{inp['id']} of {art.kind}/{art.id} cannot be read: {exc}")
                    continue
                if found is None:
                    problems.append(f"input {inp['kind']}/{inp['id']} of {art.kind}/{art.id} is not in the store")
                elif "digest" in inp and mf.content_digest(found.manifest) != inp["digest"]:
                    problems.append(f"input {inp['kind']}/{inp['id']} of {art.kind}/{art.id} has other files than it had when "
                                    f"{art.kind}/{art.id} was made (rebuilt or replaced); fix: re-run {art.manifest['stage']} with --force")
        return problems

    # ---- writing --------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the store's publication lock (waits up to ``lock_timeout`` seconds); an unwritable store is an ArtifactError."""
        try:
            lock_file = locks.open_lock(self.root / LOCK)  # closed by the with below
        except OSError as exc:
            raise unwritable(self.root, exc) from None
        with lock_file as fh:
            if not locks.wait_lock(fh, self.lock_timeout, 0.05):
                raise LockTimeoutError(f"store {self.root} is locked by another midle process for over "
                                       f"{self.lock_timeout:.0f} s; "
                                       "fix: wait for it to finish, or remove a stale .lock holder")
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def clean_tmp(self) -> None:
        """Remove what dead processes left in ``.tmp`` (call under the store's lock).

        A build is dead when its ``.lock`` can be taken; a folder without one is what a killed gc or
        republish left; an artifact a killed republish moved aside is put back if nothing replaced it.
        """
        tmp = self.root / TMP
        try:
            entries = sorted(tmp.iterdir()) if tmp.is_dir() else []
        except OSError:
            return
        names = {e.name for e in entries}
        for entry in entries:
            if entry.suffix == ".lock":
                with contextlib.suppress(OSError), open(entry, "a+") as fh:
                    if locks.try_lock(fh):
                        shutil.rmtree(tmp / entry.stem, ignore_errors=True)
                        entry.unlink(missing_ok=True)
            elif entry.name.startswith(REPLACED) and entry.is_dir():
                self._restore(entry)
            elif f"{entry.name}.lock" not in names:
                shutil.rmtree(entry, ignore_errors=True)

    def _restore(self, entry: Path) -> None:
        """Put back an artifact a killed ``--force`` republish moved aside, unless its new copy is in place."""
        kind, _, rest = entry.name.removeprefix(REPLACED).partition("-")
        id = rest.partition("-")[0]
        target = self.root / kind / id if kind in KINDS and ID.fullmatch(id) else None
        if target is not None and not target.exists():
            with contextlib.suppress(OSError):
                os.rename(entry, target)
                return
        shutil.rmtree(entry, ignore_errors=True)

    @contextlib.contextmanager
    def writer(self, kind: str, id: str) -> Iterator[Path]:
        """A fresh build folder for an artifact, alive while its lock is held; removed again unless published.

        An unwritable store is an ArtifactError.
        """
        self.kind_dir(kind)
        folder = self.root / TMP / f"{kind}-{id}-{uuid.uuid4().hex}"
        with self.lock():
            try:
                fh = locks.open_lock(folder.with_name(folder.name + ".lock"))
                fcntl.flock(fh, fcntl.LOCK_EX)
                folder.mkdir()
                self.clean_tmp()
            except OSError as exc:
                raise unwritable(self.root, exc) from None
        try:
            yield folder
        except OSError as exc:
            if exc.errno in FULL or "No space left" in str(exc):
                raise unwritable(self.root, exc) from None
            raise
        except RuntimeError as exc:  # torch.save reports a failed write so, not as an OSError
            if any(text in str(exc) for text in TORCH_WRITE_FAILED) or _full(folder):
                raise unwritable(self.root, OSError(errno.ENOSPC, "a write failed (is the disk full?)", str(folder))) from None
            raise
        finally:
            shutil.rmtree(folder, ignore_errors=True)
            with contextlib.suppress(OSError):
                os.unlink(folder.with_name(folder.name + ".lock"))
            fh.close()

    def publish(
        self,
        folder: Path,
        *,
        kind: str,
        id: str,
        stage: str,
        config: dict[str, Any],
        inputs: list[dict[str, str]],
        raw_inputs: list[dict[str, Any]] | None = None,
        seed: int | None = None,
        summary: dict[str, Any] | None = None,
        measured: dict[str, Any] | None = None,
        force: bool = False,
    ) -> tuple[Artifact, bool]:
        """Seal a built folder and move it into place; returns (artifact, published).

        ``measured``: wall times taken while building it, sealed in the manifest but, like its time of
        creation, outside the content digest, so they never change an id downstream.

        ``published`` is False when an artifact with this id already existed (another run
        made it first) and ``force`` is not set: the build is discarded.
        """
        import pyarrow.parquet as pq  # only a publication reads Parquet row counts; listing a store stays light

        files = []
        for file in sorted(p for p in folder.rglob("*") if p.is_file()):
            fsync_path(file)
            rel = file.relative_to(folder).as_posix()
            entry: dict[str, Any] = {"path": rel, "sha256": mf.sha256_file(file), "size": file.stat().st_size}
            if file.suffix == ".parquet":
                entry["rows"] = pq.read_metadata(file).num_rows
            files.append(entry)
        manifest = mf.build(
            kind=kind, id=id, stage=stage, config=config, inputs=inputs, raw_inputs=raw_inputs or [],
            files=files, seed=seed, summary=summary or {}, measured=measured,
        )
        with open(folder / mf.MANIFEST, "w", encoding="utf-8") as fh:
            fh.write(mf.canonical_json(manifest))
            fh.flush()
            os.fsync(fh.fileno())
        for sub in sorted({p.parent for p in folder.rglob("*")} | {folder}, key=lambda p: -len(p.parts)):
            fsync_path(sub)
        target = self.kind_dir(kind) / id
        with self.lock():
            if target.exists() and not force:
                return Artifact(kind, id, target, mf.read(target)), False
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                if target.exists():
                    self._replace(folder, target)
                else:
                    os.rename(folder, target)
                fsync_path(target.parent)
                self.set_latest(kind, id)
            except OSError as exc:
                raise unwritable(self.root, exc) from None
        return Artifact(kind, id, target, manifest), True

    def _replace(self, folder: Path, target: Path) -> None:
        """Put a rebuilt artifact in place of the old one: one atomic swap, else two renames that ``clean_tmp`` can undo."""
        if locks.exchange(folder, target):
            shutil.rmtree(folder, ignore_errors=True)  # the old copy, now at the build path
            return
        aside = self.root / TMP / f"{REPLACED}{target.parent.name}-{target.name}-{uuid.uuid4().hex}"
        os.rename(target, aside)
        os.rename(folder, target)
        shutil.rmtree(aside, ignore_errors=True)

    def set_latest(self, kind: str, id: str) -> None:
        """Point `<kind>/latest` at an id (call under the lock); an unwritable store is an ArtifactError."""
        try:
            write_pointer(self.kind_dir(kind) / LATEST, id + "\n")
        except OSError as exc:
            raise unwritable(self.root, exc) from None
