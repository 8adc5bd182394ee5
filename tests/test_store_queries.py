"""Store queries (newest, by lineage) against plain loops over the manifests on disk."""

from __future__ import annotations

import json
from pathlib import Path

from midle_cli.artifacts import Store


def _publish(store: Store, kind: str, id: str, inputs: list[dict[str, str]], task: str) -> None:
    with store.writer(kind, id) as folder:
        (folder / "x.json").write_text("{}")
        store.publish(folder, kind=kind, id=id, stage="test", config={}, inputs=inputs, seed=0, summary={"task": task})


def _on_disk(root: Path, kind: str) -> list[dict]:
    """Every manifest of a kind, read as JSON, in publication order (created, then id)."""
    found = [json.loads(p.read_text()) for p in (root / kind).glob("*/manifest.json")]
    return sorted(found, key=lambda m: (m["created"], m["id"]))


def test_queries_agree_with_a_plain_reading_of_the_manifests(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    for i, task in enumerate(["a", "b", "a"]):
        _publish(store, "demos", f"{i:016x}", [], task)
    _publish(store, "model", "f" * 16, [store.input_record("demos", f"{0:016x}", "demos")], "a")
    _publish(store, "model", "e" * 16, [store.input_record("demos", f"{2:016x}", "demos")], "a")
    manifests = _on_disk(store.root, "demos")
    assert [a.id for a in store.artifacts("demos")] == [m["id"] for m in manifests]
    newest = store.newest("demos")
    assert newest is not None and newest.id == manifests[-1]["id"]
    of_b = store.newest("demos", where=lambda a: a.record.summary["task"] == "b")
    assert of_b is not None and of_b.id == [m["id"] for m in manifests if m["summary"]["task"] == "b"][-1]
    assert store.newest("policy") is None and store.newest("demos", where=lambda a: False) is None
    models = _on_disk(store.root, "model")
    for demos in (f"{0:016x}", f"{1:016x}", f"{2:016x}"):
        expected = [m["id"] for m in reversed(models) if any(i["id"] == demos and i.get("role") == "demos" for i in m["inputs"])]
        assert [a.id for a in store.made_from("model", demos, role="demos")] == expected
        assert store.made_from("model", demos, role="init") == []


def test_the_typed_manifest_carries_what_the_json_says(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    _publish(store, "demos", "1" * 16, [], "a")
    _publish(store, "model", "2" * 16, [store.input_record("demos", "1" * 16, "demos")], "a")
    art = store.resolve("model", "2" * 16)
    raw = json.loads((art.path / "manifest.json").read_text())
    record = art.record
    assert (record.kind, record.id, record.created, record.stage, record.summary) == (
        raw["kind"], raw["id"], raw["created"], raw["stage"], raw["summary"])
    assert [(i.kind, i.id, i.role, i.digest) for i in record.inputs] == [
        (i["kind"], i["id"], i.get("role"), i.get("digest")) for i in raw["inputs"]]
    assert [(f.path, f.sha256, f.size) for f in record.files] == [(f["path"], f["sha256"], f["size"]) for f in raw["files"]]
    assert record.input_ids(kind="demos") == ["1" * 16] and record.input_ids(role="init") == []
