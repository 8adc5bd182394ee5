"""The artifact store: a folder of ``<kind>/<id>/`` artifacts with atomic publication.

Layout::

    <store>/<kind>/<id>/...        an artifact (its files and manifest.json)
    <store>/<kind>/latest          the id of the newest artifact of that kind
    <store>/.tmp/                  artifacts being built; never read
    <store>/.lock                  serialises publication (flock)

An artifact is built in ``.tmp/``, every file fsynced, the manifest written last, then the
folder is renamed into place under the lock, so a reader sees either nothing or a complete
artifact, and a run killed at any moment leaves only a stale ``.tmp`` entry that the next
writer removes.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

from midle_cli.artifacts import manifest as mf
from midle_cli.errors import ArtifactError, LockTimeoutError, UsageError

KINDS = ("demos", "model", "policy", "evaluation", "report", "predictions")
LATEST = "latest"
TMP = ".tmp"
LOCK = ".lock"


class Artifact(NamedTuple):
    """A published artifact."""

    kind: str
    id: str
    path: Path
    manifest: dict[str, Any]


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def unwritable(root: Path, exc: OSError) -> ArtifactError:
    """The error for a store that cannot be created or written (read-only, no permission, a file in the way; exit 4)."""
    where = exc.filename if exc.filename is not None else root
    return ArtifactError(
        f"cannot write to store {root}: {where}: {exc.strerror or exc}; nothing was published; "
        "fix: give a writable folder with --store or MIDLE_STORE, or make this one writable"
    )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """A store rooted at a folder; created on first publication."""

    def __init__(self, root: Path | str, lock_timeout: float = 120.0):
        self.root = Path(root)
        self.lock_timeout = lock_timeout
        if self.root.exists() and not self.root.is_dir():
            raise UsageError(f"store path {self.root} is a file, not a folder; fix: give a folder with --store or MIDLE_STORE")

    # ---- lookup ---------------------------------------------------------------------
    def kind_dir(self, kind: str) -> Path:
        """The folder of one artifact kind."""
        if kind not in KINDS:
            raise UsageError(f"unknown artifact kind '{kind}'; valid kinds: {', '.join(KINDS)}")
        return self.root / kind

    def latest_id(self, kind: str) -> str | None:
        """The id named by ``<kind>/latest``, or None when there is none."""
        try:
            return (self.kind_dir(kind) / LATEST).read_text().strip() or None
        except (FileNotFoundError, NotADirectoryError):  # no store yet, or a file where its folder would be
            return None

    def broken_latest(self, kind: str, id: str) -> str:
        """The message for a ``<kind>/latest`` that names an artifact not in the store."""
        return (f"{self.kind_dir(kind) / LATEST} names {kind} {id}, which is not in the store (deleted by hand?); "
                f"fix: re-run the stage that makes a {kind}, or give an id (`midle ls --kind {kind}` lists them)")

    def ids(self, kind: str) -> list[str]:
        """Ids of the published artifacts of a kind, sorted."""
        folder = self.kind_dir(kind)
        if not folder.is_dir():
            return []
        return sorted(p.name for p in folder.iterdir() if p.is_dir())

    def find(self, kind: str, id: str) -> Artifact | None:
        """The artifact with exactly this id, or None; its manifest is checked."""
        path = self.kind_dir(kind) / id
        if not path.is_dir():
            return None
        return Artifact(kind, id, path, mf.read(path))

    def resolve(self, kind: str, ref: str | None = None) -> Artifact:
        """An artifact named by None/'latest', an id, a unique id prefix or a folder path (checked); '' is a UsageError."""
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
        if os.sep in ref or path.is_dir() and (path / mf.MANIFEST).exists():
            return self._from_path(kind, path)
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
        assert found is not None
        return found

    def _from_path(self, kind: str, path: Path) -> Artifact:
        if not (path / mf.MANIFEST).exists():
            raise ArtifactError(f"{path} is not an artifact folder (no {mf.MANIFEST}); fix: give an id or an artifact folder")
        manifest = mf.read(path)
        if manifest["kind"] != kind:
            raise ArtifactError(f"{path} is a {manifest['kind']} artifact, expected {kind}; fix: give a {kind} artifact")
        return Artifact(kind, manifest["id"], path, manifest)

    def load(self, kind: str, ref: str | None = None) -> Artifact:
        """Resolve and verify every file's hash; raise ArtifactError naming the first bad file."""
        art = self.resolve(kind, ref)
        problems = self.verify(art, check_lineage=False)
        if problems:
            raise ArtifactError(problems[0])
        return art

    def all(self) -> list[Artifact]:
        """Every artifact of every kind (manifests that fail to read raise)."""
        out = []
        for kind in KINDS:
            for id in self.ids(kind):
                found = self.find(kind, id)
                if found is not None:
                    out.append(found)
        return out

    # ---- checking -------------------------------------------------------------------
    def verify(self, art: Artifact, check_lineage: bool = True) -> list[str]:
        """Problems of an artifact: files missing, changed or unlisted, inputs missing."""
        problems = []
        if art.manifest["kind"] != art.kind or (art.path.parent.name == art.kind and art.manifest["id"] != art.path.name):
            problems.append(f"{art.path / mf.MANIFEST} names {art.manifest['kind']}/{art.manifest['id']}, not its folder")
        listed = {f["path"]: f for f in art.manifest["files"]}
        for rel, entry in listed.items():
            file = art.path / rel
            if not file.is_file():
                problems.append(f"{file} is missing; re-run its stage with --force")
            elif file.stat().st_size != entry["size"] or mf.sha256_file(file) != entry["sha256"]:
                problems.append(f"{file} does not match its hash in the manifest (truncated or edited); re-run its stage with --force")
        for file in sorted(art.path.rglob("*")):
            rel = file.relative_to(art.path).as_posix()
            if file.is_file() and rel != mf.MANIFEST and rel not in listed:
                problems.append(f"{file} is not listed in the manifest; remove it")
        if check_lineage:
            for inp in art.manifest["inputs"]:
                if not (self.kind_dir(inp["kind"]) / inp["id"]).is_dir():
                    problems.append(f"input {inp['kind']}/{inp['id']} of {art.kind}/{art.id} is not in the store")
        return problems

    # ---- writing --------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the store's publication lock (waits up to ``lock_timeout`` seconds); an unwritable store is an ArtifactError."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            lock_file = open(self.root / LOCK, "a+")  # noqa: SIM115 - closed by the with below
        except OSError as exc:
            raise unwritable(self.root, exc) from None
        with lock_file as fh:
            deadline = time.monotonic() + self.lock_timeout
            while True:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise LockTimeoutError(
                            f"store {self.root} is locked by another midle process for over {self.lock_timeout:.0f} s; "
                            "fix: wait for it to finish, or remove a stale .lock holder"
                        ) from None
                    time.sleep(0.05)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def clean_tmp(self) -> None:
        """Remove build folders left behind by processes that no longer run."""
        tmp = self.root / TMP
        if not tmp.is_dir():
            return
        for entry in tmp.iterdir():
            try:
                pid = int(entry.name.rsplit("-", 2)[-2])
            except (ValueError, IndexError):
                pid = -1
            if pid != os.getpid() and (pid < 0 or not _pid_alive(pid)):
                shutil.rmtree(entry, ignore_errors=True)

    @contextlib.contextmanager
    def writer(self, kind: str, id: str) -> Iterator[Path]:
        """A fresh build folder for an artifact; removed again unless published. An unwritable store is an ArtifactError."""
        self.kind_dir(kind)
        tmp_root = self.root / TMP
        folder = tmp_root / f"{kind}-{id}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp_root.mkdir(parents=True, exist_ok=True)
            self.clean_tmp()
            folder.mkdir()
        except OSError as exc:
            raise unwritable(self.root, exc) from None
        try:
            yield folder
        finally:
            shutil.rmtree(folder, ignore_errors=True)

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
        force: bool = False,
    ) -> tuple[Artifact, bool]:
        """Seal a built folder and move it into place; returns (artifact, published).

        ``published`` is False when an artifact with this id already existed (another run
        made it first) and ``force`` is not set: the build is discarded.
        """
        import pyarrow.parquet as pq  # only a publication reads Parquet row counts; listing a store stays light

        files = []
        for file in sorted(p for p in folder.rglob("*") if p.is_file()):
            _fsync_path(file)
            rel = file.relative_to(folder).as_posix()
            entry: dict[str, Any] = {"path": rel, "sha256": mf.sha256_file(file), "size": file.stat().st_size}
            if file.suffix == ".parquet":
                entry["rows"] = pq.read_metadata(file).num_rows
            files.append(entry)
        manifest = mf.build(
            kind=kind, id=id, stage=stage, config=config, inputs=inputs, raw_inputs=raw_inputs or [],
            files=files, seed=seed, summary=summary or {},
        )
        with open(folder / mf.MANIFEST, "w", encoding="utf-8") as fh:
            fh.write(mf.canonical_json(manifest))
            fh.flush()
            os.fsync(fh.fileno())
        for sub in sorted({p.parent for p in folder.rglob("*")} | {folder}, key=lambda p: -len(p.parts)):
            _fsync_path(sub)
        target = self.kind_dir(kind) / id
        with self.lock():
            if target.exists() and not force:
                return Artifact(kind, id, target, mf.read(target)), False
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                if target.exists():
                    trash = self.root / TMP / f"trash-{id}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
                    os.rename(target, trash)
                    os.rename(folder, target)
                    shutil.rmtree(trash, ignore_errors=True)
                else:
                    os.rename(folder, target)
                _fsync_path(target.parent)
                self.set_latest(kind, id)
            except OSError as exc:
                raise unwritable(self.root, exc) from None
        return Artifact(kind, id, target, manifest), True

    def set_latest(self, kind: str, id: str) -> None:
        """Point `<kind>/latest` at an id (call under the lock); an unwritable store is an ArtifactError."""
        folder = self.kind_dir(kind)
        tmp = folder / f".{LATEST}.{os.getpid()}.tmp"
        try:
            with open(tmp, "w") as fh:
                fh.write(id + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, folder / LATEST)
            _fsync_path(folder)
        except OSError as exc:
            raise unwritable(self.root, exc) from None
