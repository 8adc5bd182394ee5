"""`midle gc`: only artifacts outside every latest lineage go, under the locks, crash-safe."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import snapshot
from pipeline_data import copy_store, midle

from midle_cli.artifacts import Store, inspect
from midle_cli.artifacts import gc as collector
from midle_cli.artifacts.pipeline_lock import pipeline_lock
from midle_cli.artifacts.store import KINDS, TMP


@pytest.fixture
def pruned(study_store, tmp_path: Path) -> tuple[Path, set[str], set[str]]:
    """A copy of the study's store plus demos D1 (seed 1) and D2 (seed 2, latest) and model M1 fitted to D1 (not latest)."""
    store = copy_store(study_store[1], tmp_path / "store")
    s = ("--store", str(store))
    made = [midle("simulate", "--episodes", "10", "--steps", "8", "--seed", str(seed), *s)[1]["artifact"]["id"] for seed in (1, 2)]
    m1 = midle("fit", "--demos", made[0], "--epochs", "1", *s)[1]["artifact"]["id"]
    m0 = midle("fit", "--demos", study_store[2]["steps"][0]["id"], "--epochs", "2", *s)[1]
    assert m0["up_to_date"] and Store(store).latest_id("model") == m0["artifact"]["id"]  # latest model is the study's again
    return store, {f"demos/{made[0]}", f"model/{m1}"}, {f"demos/{made[1]}"}


def ids(rows: list[dict]) -> set[str]:
    return {f"{r['kind']}/{r['id']}" for r in rows}


def test_dry_run_lists_what_no_latest_lineage_needs_and_removes_nothing(pruned) -> None:
    store, orphans, _ = pruned
    before = snapshot(store)
    code, out, _ = midle("gc", "--dry-run", "--store", str(store))
    assert code == 0 and out["dry_run"] and ids(out["removed"]) == orphans and out["kept"] == 7
    assert out["freed_bytes"] == sum(r["bytes"] for r in out["removed"]) > 0 and snapshot(store) == before


def test_gc_removes_the_orphans_and_keeps_every_latest_lineage_whole(pruned) -> None:
    store, orphans, newest = pruned
    code, out, _ = midle("gc", "--store", str(store))
    assert code == 0 and ids(out["removed"]) == orphans and not out["dry_run"]
    st = Store(store)
    left = {f"{k}/{i}" for k in KINDS for i in st.ids(k)}
    assert not left & orphans and newest <= left and len(left) == 7
    for kind in (k for k in KINDS if st.ids(k)):  # the study makes no predictions
        tree = inspect.lineage(st, st.resolve(kind, "latest"))
        stack = [tree]
        while stack:
            node = stack.pop()
            assert not node.get("missing"), node
            stack += node["inputs"]
    assert inspect.verify(st, None, None)[1] == [] and not list((store / TMP).glob("gc-*"))
    assert midle("gc", "--store", str(store))[1]["removed"] == []


def test_keep_n_also_keeps_the_n_newest_of_each_kind(pruned) -> None:
    store, _, _ = pruned
    code, out, _ = midle("gc", "--keep", "2", "--dry-run", "--store", str(store))
    assert code == 0 and out["removed"] == [] and out["kept"] == 9
    code, _, err = midle("gc", "--keep", "-1", "--store", str(store))
    assert code == 2 and "--keep must be >= 0" in err


def test_gc_waits_for_a_running_pipeline_and_then_is_turned_away(pruned) -> None:
    store, orphans, _ = pruned
    with pipeline_lock(store, 0):
        code, _, err = midle("gc", "--store", str(store), "--wait", "0.2")
    assert code == 4 and "is busy" in err and "midle gc waited 0.2 s" in err
    assert orphans <= {f"{k}/{i}" for k in KINDS for i in Store(store).ids(k)}


def test_a_gc_killed_before_deleting_leaves_nothing_visible_and_the_next_writer_clears_it(pruned, monkeypatch) -> None:
    store, orphans, _ = pruned

    def die(path: Path, ignore_errors: bool = False) -> None:
        raise KeyboardInterrupt  # the process stops after the renames, before any delete

    monkeypatch.setattr(collector.shutil, "rmtree", die)
    with pytest.raises(KeyboardInterrupt):
        collector.collect(Store(store))
    monkeypatch.undo()
    st = Store(store)
    assert not orphans & {f"{k}/{i}" for k in KINDS for i in st.ids(k)} and inspect.verify(st, None, None)[1] == []
    trash = sorted((store / TMP).glob("gc-*"))
    assert len(trash) == 2 and not any((store / TMP / f"{p.name}.lock").exists() for p in trash)  # gc's trash has no builder
    with st.writer("demos", "0" * 16) as live:  # another writer's live build, which the clean must keep
        st.clean_tmp()
        assert live.is_dir()
    assert not list((store / TMP).glob("gc-*"))


@pytest.mark.parametrize("args", [("gc", "--wait", "-1"), ("gc", "--keep", "-2"), ("pipeline", "--dry-run", "--wait", "-1")])
def test_a_negative_wait_or_keep_is_a_usage_error(cli, tmp_path: Path, args: tuple[str, ...]) -> None:
    result = cli(*args, "--store", str(tmp_path / "s"))
    assert result.exit_code == 2 and f"{args[-2]} must be >= 0, got {args[-1]}" in result.stderr, result.stderr
    assert not (tmp_path / "s").exists()
