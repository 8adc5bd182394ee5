"""Liveness by advisory locks, not PIDs: builds, inputs held by running stages, gc, and the atomic --force republish."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
from pathlib import Path

import pytest
from pipeline_data import midle

from midle_cli.artifacts import Store, inspect, locks
from midle_cli.artifacts import gc as collector
from midle_cli.artifacts.store import TMP

TINY = ("--task", "lunar-lander", "--set", "task.steps=6", "--episodes", "6")


def publish(store: Store, id: str, payload: bytes = b"hello", force: bool = False) -> None:
    with store.writer("demos", id) as folder:
        (folder / "x.bin").write_bytes(payload)
        store.publish(folder, kind="demos", id=id, stage="test", config={}, inputs=[], force=force)


def _hold_build(root: str, ready: mp.Queue, stop: mp.Event) -> None:
    store = Store(root)
    with store.writer("demos", "aaaa000000000001") as folder:
        (folder / "x.bin").write_bytes(b"partial")
        ready.put(folder.name)
        stop.wait(60)


def test_a_live_build_is_kept_whatever_its_name_and_a_killed_one_is_cleared(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    ready, stop = ctx.Queue(), ctx.Event()
    child = ctx.Process(target=_hold_build, args=(str(tmp_path / "s"), ready, stop))
    child.start()
    name = ready.get(timeout=30)
    assert str(child.pid) not in name  # liveness is the lock, so a writer in another PID namespace is safe
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000002")  # a writer that cleans .tmp while the other build runs
    assert (tmp_path / "s" / TMP / name).is_dir()
    os.kill(child.pid, signal.SIGKILL)
    child.join()
    publish(store, "aaaa000000000003")
    assert sorted(p.name for p in (tmp_path / "s" / TMP).iterdir()) == []


def test_a_republish_killed_between_its_renames_is_put_back_by_the_next_writer(tmp_path: Path, monkeypatch) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001", b"old")
    monkeypatch.setattr(locks, "exchange", lambda a, b: False)  # a file system without an atomic swap
    real = os.rename
    calls = []

    def rename(a: object, b: object) -> None:
        calls.append((a, b))
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed after the old copy was moved aside, before the new one is in place
        real(a, b)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        publish(store, "aaaa000000000001", b"new", force=True)
    monkeypatch.setattr(os, "rename", real)
    assert not (tmp_path / "s/demos/aaaa000000000001").exists()
    publish(Store(tmp_path / "s"), "aaaa000000000002")  # the next writer's clean puts the old copy back
    assert (tmp_path / "s/demos/aaaa000000000001/x.bin").read_bytes() == b"old"
    assert inspect.verify(Store(tmp_path / "s"), None, None)[1] == []


def test_a_force_republish_is_one_swap_that_readers_never_see_missing(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001", b"v0")
    target = tmp_path / "s/demos/aaaa000000000001"
    missing, done = [], threading.Event()

    def watch() -> None:
        while not done.is_set():
            if not (target / "manifest.json").is_file():
                missing.append(1)

    reader = threading.Thread(target=watch)
    reader.start()
    for i in range(12):
        publish(store, "aaaa000000000001", f"v{i + 1}".encode(), force=True)
    done.set()
    reader.join()
    assert missing == [] and (target / "x.bin").read_bytes() == b"v12"
    assert inspect.verify(store, None, None)[1] == []


def test_gc_keeps_what_another_process_holds_and_its_lineage(tmp_path: Path) -> None:
    store = Store(tmp_path / "s")
    publish(store, "aaaa000000000001")
    publish(store, "aaaa000000000002")  # latest; 01 is unreferenced
    reader = Store(tmp_path / "s")
    held = reader.resolve("demos", "aaaa000000000001")
    assert locks.in_use(store.root, "demos", held.id)
    assert collector.collect(Store(tmp_path / "s")).removed == []
    reader.release()
    assert [a.id for a in collector.collect(Store(tmp_path / "s")).removed] == ["aaaa000000000001"]
    assert not locks.input_lock_path(store.root, "demos", "aaaa000000000001").exists()


def test_an_up_to_date_stage_holds_its_artifact_before_verifying_so_gc_cannot_leave_latest_dangling(cli, tmp_path: Path,
                                                                                                   monkeypatch) -> None:
    root = tmp_path / "s"
    first = cli("simulate", *TINY, "--seed", "1", "--store", str(root), "--json")
    cli("simulate", *TINY, "--seed", "2", "--store", str(root))  # now latest: seed 1 is garbage
    real = Store.verify

    def verify_then_gc(self: Store, art, check_lineage: bool = True) -> list[str]:
        collector.collect(Store(root))  # gc runs in the window between the verify and set_latest
        return real(self, art, check_lineage)

    monkeypatch.setattr(Store, "verify", verify_then_gc)
    again = cli("simulate", *TINY, "--seed", "1", "--store", str(root), "--json")
    monkeypatch.setattr(Store, "verify", real)
    assert again.exit_code == 0 and '"up_to_date": true' in again.stdout, again.stderr
    assert '"id"' in first.stdout and Store(root).latest_id("demos") in first.stdout
    assert inspect.verify(Store(root), None, None)[1] == []


def _other_user(root: Path, spare: str, started: threading.Event, gc_done: threading.Event, stop: threading.Event,
                removed: list[str]) -> None:
    """Once the stage is under way: move ``latest`` on (so only the stage's lock keeps its input), then gc in a loop."""
    started.wait(60)
    store = Store(root)
    with store.lock():
        store.set_latest("demos", spare)
    for _ in range(3):
        removed.extend(a.id for a in collector.collect(Store(root)).removed)
    gc_done.set()
    while not stop.is_set():
        removed.extend(a.id for a in collector.collect(Store(root)).removed)


def test_gc_in_a_loop_never_removes_the_input_of_a_running_stage(tmp_path: Path, monkeypatch) -> None:
    from midle_cli.stages import fit

    root = tmp_path / "s"
    code, out, err = midle("simulate", *TINY, "--seed", "0", "--store", str(root))
    assert code == 0, err
    spare, real_train = out["artifact"]["id"], fit.train
    code, out, err = midle("simulate", *TINY, "--seed", "1", "--store", str(root))  # latest: the fit's input
    target, removed = out["artifact"]["id"], []
    started, gc_done, stop = threading.Event(), threading.Event(), threading.Event()

    def train(*args, **kwargs):  # the fit has read its input; gc runs before it trains
        started.set()
        gc_done.wait(60)
        return real_train(*args, **kwargs)

    monkeypatch.setattr(fit, "train", train)
    user = threading.Thread(target=_other_user, args=(root, spare, started, gc_done, stop, removed))
    user.start()
    code, out, err = midle("fit", "--epochs", "3", "--store", str(root))
    stop.set()
    user.join()
    assert code == 0 and gc_done.is_set(), err
    assert [i["id"] for i in Store(root).resolve("model", out["artifact"]["id"]).manifest["inputs"]] == [target]
    assert target not in removed and target in Store(root).ids("demos")
    assert inspect.verify(Store(root), None, None)[1] == []
