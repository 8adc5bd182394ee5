"""The artifact store: publication, lookup, tamper detection, crashes and concurrent writers."""

from __future__ import annotations

import errno
import json
import multiprocessing as mp
import os
import shutil
import signal
from pathlib import Path

import pytest

from midle_cli.artifacts import Store, inspect
from midle_cli.artifacts.manifest import artifact_id, canonical_json
from midle_cli.artifacts.pointers import POINTER_BYTES, read_pointer
from midle_cli.artifacts.store import unwritable
from midle_cli.errors import ArtifactError, LockTimeoutError, UsageError


def publish(store: Store, id: str, payload: bytes = b"hello", kind: str = "demos") -> None:
    with store.writer(kind, id) as folder:
        (folder / "data").mkdir()
        (folder / "data" / "x.bin").write_bytes(payload)
        store.publish(folder, kind=kind, id=id, stage="test", config={"a": 1}, inputs=[], seed=0, summary={"n": 1})


def test_publish_then_find_resolve_and_latest(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    publish(store, "aaaa000000000002")
    assert store.latest_id("demos") == "aaaa000000000002"
    assert store.resolve("demos").id == "aaaa000000000002"
    assert store.resolve("demos", "aaaa000000000001").id == "aaaa000000000001"
    assert store.resolve("demos", str(tmp_path / "s" / "demos" / "aaaa000000000001")).id == "aaaa000000000001"
    with pytest.raises(ArtifactError, match=r"'aaaa' matches 2 demos artifacts .*give more characters"):
        store.resolve("demos", "aaaa")
    with pytest.raises(ArtifactError, match=r"no demos artifact matches 'bbbb'"):
        store.resolve("demos", "bbbb")
    with pytest.raises(ArtifactError, match=r"no model artifact in store"):
        store.resolve("model")
    assert store.verify(store.resolve("demos")) == []
    assert not list((tmp_path / "s" / ".tmp").iterdir()), "no build folder is left behind"


def test_an_empty_reference_is_a_usage_error_not_the_only_artifact(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    with pytest.raises(UsageError, match=r"an empty demos reference matches every demos artifact; fix: give an id"):
        store.resolve("demos", "")
    with pytest.raises(UsageError, match=r"an empty artifact reference"):
        inspect.find_any(store, "", None)


def test_a_folder_that_is_not_an_artifact_is_named_as_such_and_never_to_be_deleted(tmp_path: Path, cli) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    with pytest.raises(ArtifactError, match=r"is not an artifact folder \(no manifest.json\); fix: give an id") as exc:
        inspect.find_any(store, str(tmp_path), None)
    assert "delete" not in str(exc.value)
    for command in ("show", "verify"):
        result = cli(command, str(tmp_path), "--store", str(tmp_path / "s"))
        assert result.exit_code == 4 and "is not an artifact folder" in result.stderr and "delete" not in result.stderr
    assert inspect.find_any(store, str(tmp_path / "s" / "demos" / "aaaa000000000001"), None).id == "aaaa000000000001"


def test_a_latest_pointer_to_a_missing_artifact_is_named_and_verify_reports_it(tmp_path: Path, cli) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    publish(store, "aaaa000000000002")
    (tmp_path / "s/demos/latest").write_text("aaaa000000000003\n")
    with pytest.raises(ArtifactError, match=r"demos/latest names demos aaaa000000000003, which is not in the store .*fix: re-run"):
        store.resolve("demos")
    result = cli("verify", "--store", str(tmp_path / "s"))
    assert result.exit_code == 4 and "demos/latest names demos aaaa000000000003, which is not in the store" in result.stderr


@pytest.mark.parametrize("text", ["aaaa", "../../outside/demos/aaaa000000000001", "/tmp/x/aaaa000000000001", "demos/aaaa000000000001"])
def test_a_latest_pointer_that_is_not_a_bare_id_is_refused_and_reported_by_verify(tmp_path: Path, cli, text: str) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    outside = tmp_path / "outside/demos/aaaa000000000001"
    outside.parent.mkdir(parents=True)
    shutil.copytree(tmp_path / "s/demos/aaaa000000000001", outside)
    (tmp_path / "s/demos/latest").write_text(text + "\n")
    with pytest.raises(ArtifactError, match=r"demos/latest holds '.*', not the bare id of a demos artifact \(16 hex digits\); fix: del"):
        store.resolve("demos")
    result = cli("verify", "--store", str(tmp_path / "s"))
    assert result.exit_code == 4 and "not the bare id of a demos artifact" in result.stderr and "Traceback" not in result.stderr


def test_latest_without_a_kind_asks_for_one(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    with pytest.raises(UsageError, match=r"'latest' needs a kind; fix: add --kind \(demos, model"):
        inspect.find_any(store, "latest", None)
    assert inspect.find_any(store, "latest", "demos").id == "aaaa000000000001"


def test_an_id_of_another_kind_is_named_as_such(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    with pytest.raises(ArtifactError, match=r"'aaaa' is a demos artifact, not a model artifact; fix: give a model artifact"):
        store.resolve("model", "aaaa")


def test_verify_of_a_store_that_does_not_exist_is_exit_4(tmp_path: Path, cli) -> None:
    result = cli("verify", "--store", str(tmp_path / "typo"))
    assert result.exit_code == 4 and f"store {tmp_path / 'typo'} does not exist" in result.stderr
    result = cli("ls", "--store", str(tmp_path / "typo"))
    assert result.exit_code == 0 and f"no store at {tmp_path / 'typo'}" in result.stderr


def test_a_second_publication_of_the_same_id_keeps_the_first(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001", b"first")
    with store.writer("demos", "aaaa000000000001") as folder:
        (folder / "x.bin").write_bytes(b"second")
        art, published = store.publish(folder, kind="demos", id="aaaa000000000001", stage="t", config={}, inputs=[])
    assert not published
    assert (art.path / "data" / "x.bin").read_bytes() == b"first"


@pytest.mark.parametrize("target", ["manifest.json", "data/x.bin"])
def test_one_edited_byte_is_detected_and_names_the_file(tmp_path: Path, target: str) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    path = tmp_path / "s" / "demos" / "aaaa000000000001" / target
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] = (raw[len(raw) // 2] + 1) % 256 or 32
    path.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=target.replace(".", r"\.")):
        store.load("demos", "aaaa000000000001")


def test_whitespace_only_edit_of_the_manifest_is_detected(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    path = tmp_path / "s" / "demos" / "aaaa000000000001" / "manifest.json"
    path.write_text(path.read_text().replace("\n", "\n ", 1))
    with pytest.raises(ArtifactError, match="modified after it was written"):
        store.find("demos", "aaaa000000000001")


def test_missing_and_unlisted_files_are_reported(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    folder = tmp_path / "s" / "demos" / "aaaa000000000001"
    (folder / "data" / "x.bin").unlink()
    (folder / "extra.txt").write_text("?")
    problems = store.verify(store.find("demos", "aaaa000000000001"))
    assert any("x.bin is missing" in p for p in problems) and any("extra.txt is not listed" in p for p in problems)


def test_store_path_that_is_a_file(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="is a file, not a folder"):
        Store(tmp_path / "file")


def test_a_store_that_cannot_be_created_is_an_artifact_error_naming_it(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    store = Store(tmp_path / "file" / "sub")  # a file stands where the store's parent folder should be
    with pytest.raises(ArtifactError, match=r"cannot write to store .*file/sub.*fix: give a writable folder"):
        publish(store, "aaaa000000000001")
    with pytest.raises(ArtifactError, match=r"cannot write to store"):
        with store.lock():
            pass
    assert store.latest_id("demos") is None


def test_a_kind_folder_that_cannot_be_written_fails_cleanly_and_publishes_nothing(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001", kind="model")
    (tmp_path / "s" / "demos").write_text("not a folder")
    with pytest.raises(ArtifactError, match=r"cannot write to store .*nothing was published"):
        publish(store, "aaaa000000000002")
    assert store.ids("demos") == [] and not list((tmp_path / "s" / ".tmp").iterdir())


def test_an_unwritable_store_is_exit_4_on_one_line(cli, tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    result = cli("simulate", "--episodes", "2", "--steps", "3", "--store", str(tmp_path / "file" / "sub"))
    assert result.exit_code == 4, result.stderr
    assert result.stderr.count("\n") == 1 and "cannot write to store" in result.stderr and "internal error" not in result.stderr


def test_stale_build_folders_of_dead_processes_are_removed(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    stale = tmp_path / "s" / ".tmp" / "demos-aaaa000000000009-999999999-deadbeef"
    stale.mkdir(parents=True)
    publish(store, "aaaa000000000001")
    assert not stale.exists()


def _writer(root: str, id: str, delay: float) -> None:
    import time

    store = Store(root)
    with store.writer("demos", id) as folder:
        (folder / "x.bin").write_bytes(os.urandom(1000))
        time.sleep(delay)
        store.publish(folder, kind="demos", id=id, stage="t", config={}, inputs=[])


def test_concurrent_writers_of_one_id_leave_one_valid_artifact(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(str(tmp_path / "s"), "aaaa000000000001", 0.01 * i)) for i in range(6)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    assert all(p.exitcode == 0 for p in procs)
    store = Store(tmp_path / "s")
    assert store.ids("demos") == ["aaaa000000000001"]
    assert store.verify(store.resolve("demos")) == []
    assert not list((tmp_path / "s" / ".tmp").iterdir())


def test_a_writer_killed_mid_build_leaves_nothing_visible(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    p = ctx.Process(target=_writer, args=(str(tmp_path / "s"), "aaaa000000000001", 30.0))
    p.start()
    build = tmp_path / "s" / ".tmp"
    for _ in range(200):
        if build.is_dir() and any(build.iterdir()):
            break
        p.join(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.join()
    store = Store(tmp_path / "s")
    assert store.ids("demos") == [] and store.latest_id("demos") is None
    publish(store, "aaaa000000000002")  # the next run succeeds and cleans up
    assert store.ids("demos") == ["aaaa000000000002"]
    assert not list(build.iterdir())


def test_lock_timeout_is_a_clear_error(tmp_path: Path) -> None:
    store = Store(tmp_path / "s", lock_timeout=0.2)
    other = Store(tmp_path / "s", lock_timeout=0.2)
    with store.lock():
        ctx = mp.get_context("fork")
        q = ctx.Queue()

        def try_lock() -> None:
            try:
                with other.lock():
                    q.put("locked")
            except LockTimeoutError as exc:
                q.put(str(exc))

        p = ctx.Process(target=try_lock)
        p.start()
        p.join(10)
        assert "is locked by another midle process" in q.get(timeout=5)


def test_id_depends_on_config_inputs_and_nothing_else() -> None:
    a = artifact_id("demos", "simulate", {"x": 1, "y": [1, 2]}, [], [])
    assert a == artifact_id("demos", "simulate", json.loads(canonical_json({"y": [1, 2], "x": 1})), [], [])
    assert a != artifact_id("demos", "simulate", {"x": 2, "y": [1, 2]}, [], [])
    assert a != artifact_id("demos", "simulate", {"x": 1, "y": [1, 2]}, [{"kind": "demos", "id": "0" * 16}], [])
    assert len(a) == 16


def _reseal(folder: Path, edit) -> None:
    """Edit an artifact's manifest as an attacker would, and recompute its seal."""
    from midle_cli.artifacts import manifest as mf

    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest)
    manifest["seal"] = mf.seal(manifest)
    (folder / "manifest.json").write_text(mf.canonical_json(manifest))


@pytest.mark.parametrize("path", ["/etc/hostname", "../../outside.bin", "data/../../../outside.bin", "data//x.bin", "manifest.json"])
def test_a_manifest_listing_a_file_outside_its_artifact_is_refused_and_the_file_not_read(tmp_path: Path, cli, path: str) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    (tmp_path / "outside.bin").write_bytes(b"outside")
    folder = tmp_path / "s/demos/aaaa000000000001"
    entry = {"path": path, "sha256": "0" * 64, "size": 7}
    _reseal(folder, lambda m: m["files"].append(entry))
    with pytest.raises(ArtifactError, match=r"manifest.json lists files outside the artifact: '.*' (is not a relative|has an empty|names)"):
        store.resolve("demos")
    result = cli("verify", "--store", str(tmp_path / "s"))
    assert result.exit_code == 4 and "lists files outside the artifact" in result.stderr and "Traceback" not in result.stderr


def test_a_symlinked_file_in_an_artifact_is_a_problem_even_with_the_right_hash(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    folder = tmp_path / "s/demos/aaaa000000000001"
    (tmp_path / "copy.bin").write_bytes((folder / "data/x.bin").read_bytes())
    (folder / "data/x.bin").unlink()
    (folder / "data/x.bin").symlink_to(tmp_path / "copy.bin")
    (folder / "extra").symlink_to(tmp_path)
    problems = store.verify(store.resolve("demos"))
    assert any("x.bin is a symlink (or under one)" in p for p in problems) and any("extra is a symlink" in p for p in problems)


def test_ids_hash_an_inputs_content_and_a_copy_whose_content_disagrees_with_its_id_is_refused(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001", b"weights")
    record = store.input_record("demos", "aaaa000000000001", "demos")
    copy = tmp_path / "elsewhere/demos/aaaa000000000001"
    shutil.copytree(tmp_path / "s/demos/aaaa000000000001", copy)
    (copy / "data/x.bin").write_bytes(b"foreign")
    from midle_cli.artifacts.manifest import sha256_file

    _reseal(copy, lambda m: m["files"][0].update(sha256=sha256_file(copy / "data/x.bin"), size=7))
    with pytest.raises(ArtifactError, match=r"elsewhere/demos/aaaa000000000001 claims to be demos aaaa000000000001, but its files differ"):
        store.resolve("demos", str(copy))
    other = Store(tmp_path / "t")  # a store without that id takes the copy, but under another digest, so other ids downstream
    assert other.resolve("demos", str(copy)).id == "aaaa000000000001"
    foreign = other.input_record("demos", "aaaa000000000001", "demos")
    assert foreign["digest"] != record["digest"]
    assert artifact_id("model", "fit", {}, [foreign], []) != artifact_id("model", "fit", {}, [record], [])


def test_verify_names_an_input_rebuilt_with_other_content_since(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001", b"v1")
    with store.writer("model", "bbbb000000000001") as folder:
        (folder / "w.bin").write_bytes(b"w")
        store.publish(folder, kind="model", id="bbbb000000000001", stage="fit", config={}, seed=0,
                      inputs=[store.input_record("demos", "aaaa000000000001", "demos")])
    assert inspect.verify(store, None, None)[1] == []
    with store.writer("demos", "aaaa000000000001") as folder:
        (folder / "data").mkdir()
        (folder / "data/x.bin").write_bytes(b"v2")
        store.publish(folder, kind="demos", id="aaaa000000000001", stage="test", config={}, inputs=[], force=True)
    assert inspect.verify(store, None, None)[1] == [
        "input demos/aaaa000000000001 of model/bbbb000000000001 has other files than it had when model/bbbb000000000001 was made "
        "(rebuilt or replaced); fix: re-run fit with --force"]


# ---- pointer files are read as what they are ----------------------------------------------------------------------------
@pytest.mark.parametrize("what", ["zero", "fifo", "outside", "big", "folder"])
def test_a_latest_pointer_that_is_not_a_short_plain_file_is_refused_unread(tmp_path: Path, cli, what: str) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    latest = tmp_path / "s/demos/latest"
    latest.unlink()
    secret = tmp_path / "secret.txt"
    secret.write_text("a private line\n")
    {"zero": lambda: latest.symlink_to("/dev/zero"), "fifo": lambda: os.mkfifo(latest), "outside": lambda: latest.symlink_to(secret),
     "big": lambda: latest.write_text("aaaa000000000001" + "x" * 10_000_000), "folder": lambda: latest.mkdir()}[what]()
    shape = {"zero": "a symlink", "fifo": "a FIFO", "outside": "a symlink", "big": "10000016 bytes, more than the 256",
             "folder": "a folder"}[what]
    with pytest.raises(ArtifactError, match=rf"demos/latest (is|holds) {shape}.*fix: delete it, or re-run the stage that makes a demos"):
        store.latest_id("demos")
    result = cli("verify", "--store", str(tmp_path / "s"))
    assert result.exit_code == 4 and "private" not in result.stderr and "x" * 50 not in result.stderr
    assert result.stderr.count("\n") == 1 and len(result.stderr) < 400


def test_a_pointer_reads_at_most_its_bytes_and_none_when_absent(tmp_path: Path) -> None:
    assert read_pointer(tmp_path / "none", "fix it") is None
    assert read_pointer(tmp_path / "no-folder" / "latest", "fix it") is None
    (tmp_path / "p").write_text("x" * POINTER_BYTES)
    assert read_pointer(tmp_path / "p", "fix it") == "x" * POINTER_BYTES
    (tmp_path / "p").write_text("\n" * (POINTER_BYTES + 1))
    with pytest.raises(ArtifactError, match=r"holds 257 bytes, more than the 256 of a pointer file, starting ''; fix: fix it"):
        read_pointer(tmp_path / "p", "fix it")


def test_a_kind_folder_that_can_be_listed_but_not_searched_is_exit_4(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    real = Path.is_dir

    def denied(self: Path) -> bool:
        if self.name == "aaaa000000000001":
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "is_dir", denied)
    with pytest.raises(ArtifactError, match=r"aaaa000000000001 cannot be read \(Permission denied\); fix: make .*/demos readable"):
        store.find("demos", "aaaa000000000001")
    _, problems = inspect.verify(store, None, None)
    assert any("cannot be read (Permission denied)" in p for p in problems)


@pytest.mark.parametrize(("code", "fix"), [(errno.ENOSPC, "free space on its disk"), (errno.EROFS, "mount this one writable"),
                                           (errno.EACCES, "make this one writable"), (errno.ENAMETOOLONG, "use a shorter path")])
def test_a_store_that_cannot_be_written_names_the_fix_of_its_cause(tmp_path: Path, code: int, fix: str) -> None:
    error = unwritable(tmp_path, OSError(code, os.strerror(code), str(tmp_path / ".lock")))
    assert str(error).endswith(f"fix: give a writable folder with --store or MIDLE_STORE, or {fix}") and error.exit_code == 4
