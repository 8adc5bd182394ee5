"""Artifacts from someone else: a pickle planted in any file of any kind, resealed, never runs, and every reader names the file.

Whoever can write a store can recompute the hashes and the seal, so the seal is no defence here:
each file is replaced by a pickle whose unpickling would create a marker folder, the manifest is
resealed as an attacker would, and every command that reads that kind must exit 4 naming the file
while the marker never appears.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
from pipeline_data import copy_store, midle

from midle_cli.artifacts import KINDS, Store
from midle_cli.artifacts import manifest as mf


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.mkdir, (self.marker,))


def _reseal(folder: Path, rel: str) -> None:
    manifest = json.loads((folder / mf.MANIFEST).read_text())
    for entry in manifest["files"]:
        if entry["path"] == rel:
            entry.update(sha256=mf.sha256_file(folder / rel), size=(folder / rel).stat().st_size)
    manifest["seal"] = mf.seal(manifest)
    (folder / mf.MANIFEST).write_text(mf.canonical_json(manifest))


def _readers(kind: str, id: str) -> list[tuple[str, ...]]:
    """Every command that reads an artifact of this kind, given by id."""
    quick = {
        "demos": [("fit", "--demos", id, "--epochs", "1"), ("report", "--demos", id), ("predict", "--demos", id)],
        "model": [("teach", "--model", id, "--timesteps", "64"), ("report", "--model", id), ("fit", "--score-only", "--model", id),
                  ("predict", "--model", id)],
        "policy": [("evaluate", "--policy", id), ("simulate", "--policy", id, "--episodes", "2")],
        "evaluation": [("report", "--evaluation", id)],
        "report": [],
        "predictions": [],
        "paper": [],
    }
    return [("verify", id, "--kind", kind), *quick[kind]]


@pytest.fixture(scope="module")
def planted_store(study_store, tmp_path_factory) -> Path:
    store = copy_store(study_store[1], tmp_path_factory.mktemp("untrusted") / "store")
    code, _, err = midle("predict", "--store", str(store))
    assert code == 0, err
    from midle_cli.stages import paper  # a study with paper = true makes one; the miniature study does not

    paper.run("small", Store(store), [paper.Source("lander", "lunar-lander, likelihood learner", Store(store).resolve("report").id)])
    return store


@pytest.mark.parametrize("kind", KINDS)
def test_a_pickle_planted_in_any_file_and_resealed_never_runs_and_every_reader_names_the_file(planted_store, tmp_path, kind) -> None:
    store = Store(planted_store)
    art = store.resolve(kind)
    marker = tmp_path / "payload-ran"
    payload = pickle.dumps(_Payload(marker))
    files = [f["path"] for f in art.manifest["files"]]
    assert files, kind
    failures = []
    for rel in files:
        original, sealed = (art.path / rel).read_bytes(), (art.path / mf.MANIFEST).read_text()
        (art.path / rel).write_bytes(payload)
        _reseal(art.path, rel)
        try:
            for command in _readers(kind, art.id):
                code, out, err = midle(*command, "--store", str(planted_store))
                said = json.dumps(out) if command[0] == "verify" else err  # verify lists its problems in its --json
                if code != 4 or rel not in said or len(err.strip().splitlines()) > 1:
                    failures.append((rel, command[0], code, err.strip()[-300:]))
        finally:
            (art.path / rel).write_bytes(original)
            (art.path / mf.MANIFEST).write_text(sealed)
        assert not marker.exists(), f"unpickling {rel} of {kind} ran the payload"
    assert failures == []
    assert midle("verify", "--store", str(planted_store))[0] == 0


def test_a_copied_model_folder_with_other_weights_is_refused_by_path_and_hashed_apart_elsewhere(tmp_path) -> None:
    import shutil

    import torch

    store = tmp_path / "store"
    assert midle("simulate", "--task", "lunar-lander", "--set", "task.steps=4", "--episodes", "4", "--store", str(store))[0] == 0
    code, out, err = midle("fit", "--epochs", "1", "--set", "fit.response_episodes=0", "--store", str(store))
    assert code == 0, err
    model = Store(store).resolve("model", out["artifact"]["id"])
    copy = tmp_path / "elsewhere" / model.id
    shutil.copytree(model.path, copy)
    weights = torch.load(copy / "weights.pt", weights_only=True)
    torch.save({k: v + 1.0 if v.is_floating_point() else v for k, v in weights.items()}, copy / "weights.pt")  # foreign weights
    _reseal(copy, "weights.pt")
    code, _, err = midle("teach", "--model", str(copy), "--timesteps", "64", "--store", str(store))
    assert code == 4 and f"{copy} claims to be model {model.id}, but its files differ" in err, err
    other = Store(tmp_path / "other")  # a store without that id takes the copy, but its digest (so every id made from it) differs
    assert other.resolve("model", str(copy)).id == model.id
    assert other.input_record("model", model.id, "model")["digest"] != Store(store).input_record("model", model.id, "model")["digest"]


@pytest.mark.parametrize("kind", ["model", "policy"])
def test_a_tensor_file_whose_pickle_calls_a_function_is_a_problem_for_verify_as_for_the_loader(planted_store, tmp_path, kind) -> None:
    """A real torch zip whose data.pkl was replaced (a call of any function: os.system, here Path.mkdir), resealed: verify's check of
    the file is the loaders' own (weights_only), so it names the file (exit 4), as every reader does, and nothing runs."""
    import zipfile

    art = Store(planted_store).resolve(kind)
    rel = next(f["path"] for f in art.manifest["files"] if f["path"].endswith(".pt"))
    original, sealed = (art.path / rel).read_bytes(), (art.path / mf.MANIFEST).read_text()
    marker = tmp_path / "payload-ran"
    with zipfile.ZipFile(art.path / rel) as src:
        entries = {name: src.read(name) for name in src.namelist()}
    entries[next(n for n in entries if n.endswith("data.pkl"))] = pickle.dumps(_Payload(marker), protocol=2)
    with zipfile.ZipFile(art.path / rel, "w") as dst:
        for name, data in entries.items():
            dst.writestr(name, data)
    _reseal(art.path, rel)
    try:
        assert zipfile.is_zipfile(art.path / rel)
        code, out, _ = midle("verify", art.id, "--kind", kind, "--store", str(planted_store))
        assert code == 4 and any(rel in p and "as the loaders read it (weights_only)" in p for p in out["problems"]), out
        for command in _readers(kind, art.id)[1:2]:
            code, _, err = midle(*command, "--store", str(planted_store))
            assert code == 4 and rel in err, err
    finally:
        (art.path / rel).write_bytes(original)
        (art.path / mf.MANIFEST).write_text(sealed)
    assert not marker.exists()
