"""Tags: names for artifacts that every stage reads like an id, that gc keeps with their lineage, written atomically."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from pipeline_data import copy_store, midle
from typer.testing import CliRunner

from midle_cli.artifacts import Store
from midle_cli.artifacts.pointers import Tag, read_tag
from midle_cli.artifacts.store import KINDS
from midle_cli.cli import app


@pytest.fixture
def tagged(study_store, tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A copy of the study's store and {step label: artifact id} of its run."""
    store = copy_store(study_store[1], tmp_path / "store")
    return store, {s["step"]: s["id"] for s in study_store[2]["steps"]}


def everything(store: Path) -> set[str]:
    return {f"{k}/{i}" for k in KINDS for i in Store(store).ids(k)}


def test_gc_never_removes_a_tagged_artifact_or_its_lineage(tagged) -> None:
    store, _ = tagged
    s = ("--store", str(store))
    d1 = midle("simulate", "--episodes", "6", "--steps", "8", "--seed", "7", *s)[1]["artifact"]["id"]
    m1 = midle("fit", "--demos", d1, "--epochs", "1", *s)[1]["artifact"]["id"]
    d2 = midle("simulate", "--episodes", "6", "--steps", "8", "--seed", "8", *s)[1]["artifact"]["id"]
    m2 = midle("fit", "--demos", d2, "--epochs", "1", *s)[1]["artifact"]["id"]
    midle("simulate", "--episodes", "6", "--steps", "8", "--seed", "9", *s)  # the newest demos and model: latest moves on
    midle("fit", "--demos", "latest", "--epochs", "1", *s)
    assert midle("tag", "keep-me", m1, *s)[0] == 0
    code, out, _ = midle("gc", *s)
    removed = {f"{r['kind']}/{r['id']}" for r in out["removed"]}
    assert code == 0 and removed == {f"demos/{d2}", f"model/{m2}"}  # the untagged pair goes, the tagged one stays whole
    left = everything(store)
    assert {f"model/{m1}", f"demos/{d1}"} <= left and not removed & left
    assert midle("verify", *s)[0] == 0
    assert midle("untag", "keep-me", *s)[0] == 0
    code, out, _ = midle("gc", *s)
    assert {f"{r['kind']}/{r['id']}" for r in out["removed"]} == {f"demos/{d1}", f"model/{m1}"}


def test_a_tag_works_wherever_an_artifact_reference_does(tagged) -> None:
    store, ids = tagged
    s = ("--store", str(store))
    for name, label in [("g-demos", "simulate"), ("g-model", "fit"), ("g-teach", "teach active-teach"), ("g-oracle", "teach oracle"),
                        ("g-eval", "evaluate")]:
        assert midle("tag", name, ids[label], *s)[0] == 0
    # the same settings as the study's steps: each stage, given tags, finds exactly the study's artifact up to date
    fit = midle("fit", "--demos", "g-demos", "--epochs", "2", *s)[1]
    assert fit["up_to_date"] and fit["artifact"]["id"] == ids["fit"]
    teach_args = ("--timesteps", "512", "--n-envs", "8", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64")
    teach = midle("teach", "--model", "g-model", "--baseline", "oracle", *teach_args, *s)[1]
    assert teach["up_to_date"] and teach["artifact"]["id"] == ids["teach oracle"]
    ev = midle("evaluate", "--policy", "g-teach", "--policy", "g-oracle", "--seeds", "2", "--episodes", "3", "--workers", "1", *s)[1]
    assert ev["up_to_date"] and ev["artifact"]["id"] == ids["evaluate"]
    code, stats, _ = midle("report", "--evaluation", "g-eval", "--model", "g-model", "--demos", "g-demos", "--format", "json", *s)
    assert code == 0 and stats["id"] == ids["report"]
    tuned = midle("fit", "--demos", "g-demos", "--init-from", "g-model", "--epochs", "1", *s)[1]
    assert tuned["artifact"]["id"] != ids["fit"]
    assert {i["role"]: i["id"] for i in Store(store).find("model", tuned["artifact"]["id"]).manifest["inputs"]}["init"] == ids["fit"]
    shown = midle("show", "g-model", *s)[1]
    assert shown["manifest"]["id"] == ids["fit"] and shown["tags"] == ["g-model"]
    listed = {r["id"]: r["tags"] for r in midle("ls", "--kind", "policy", *s)[1]["artifacts"]}
    assert listed[ids["teach active-teach"]] == ["g-teach"]


def test_a_tag_of_the_wrong_kind_or_gone_is_exit_4_naming_the_tag(tagged) -> None:
    store, ids = tagged
    s = ("--store", str(store))
    midle("tag", "g-model", ids["fit"], *s)
    code, _, err = midle("fit", "--demos", "g-model", *s)
    assert code == 4 and "tag 'g-model' names a model artifact" in err and "not a demos artifact" in err
    code, _, err = midle("fit", "--demos", "no-such-tag", *s)
    assert code == 4 and "no artifact or tag matches 'no-such-tag'" in err
    (store / "tags" / "g-gone").write_text(f"model {'0' * 16}\n")
    code, out, _ = midle("verify", *s)
    assert code == 4 and any("tag 'g-gone' names model 0000000000000000, which is not in the store" in p for p in out["problems"])


@pytest.mark.parametrize(("name", "why"), [("abc123", "hex digit"), ("latest", "not 'latest'"), ("_x", "starting with"),
                                           ("a/b", "letters, digits"), ("x" * 65, "1-64")])
def test_bad_tag_names_are_usage_errors_and_write_nothing(tagged, name: str, why: str) -> None:
    store, ids = tagged
    code, _, err = midle("tag", name, ids["fit"], "--store", str(store))
    assert code == 2 and why in err and len(err.strip().splitlines()) == 1
    assert not (store / "tags").exists()


def test_moving_a_tag_needs_force_and_the_file_is_replaced_whole(tagged) -> None:
    store, ids = tagged
    s = ("--store", str(store))
    midle("tag", "best", ids["teach oracle"], *s)
    code, _, err = midle("tag", "best", ids["teach active-teach"], *s)
    assert code == 2 and "already names policy" in err and "--force" in err
    assert read_tag(Store(store).root, "best") == Tag("best", "policy", ids["teach oracle"])
    code, out, _ = midle("tag", "best", ids["teach active-teach"], "--force", *s)
    assert code == 0 and out["previous"]["id"] == ids["teach oracle"]
    assert (store / "tags" / "best").read_text() == f"policy {ids['teach active-teach']}\n"
    assert sorted(p.name for p in (store / "tags").iterdir()) == ["best"]  # no temporary file left behind


@pytest.mark.parametrize("what", ["zero", "fifo", "outside", "big", "long-id"])
def test_a_tag_that_is_not_a_short_plain_file_is_refused_unread_skipped_by_ls_and_reported(tagged, tmp_path: Path, what: str) -> None:
    store, ids = tagged
    s = ("--store", str(store))
    path = store / "tags" / "x"
    path.parent.mkdir(exist_ok=True)
    secret = tmp_path / "secret.txt"
    secret.write_text("a private line\n")
    {"zero": lambda: path.symlink_to("/dev/zero"), "fifo": lambda: os.mkfifo(path), "outside": lambda: path.symlink_to(secret),
     "big": lambda: path.write_text("demos " + "x" * 10_000_000), "long-id": lambda: path.write_text(f"model {'a' * 200}\n")}[what]()
    why = {"zero": "is a symlink", "fifo": "is a FIFO", "outside": "is a symlink", "big": "holds 10000006 bytes, more than the 256",
           "long-id": "should hold '<kind> <16-hex-digit id>', got 'model aaaa"}[what]
    for command in (("show", "x"), ("fit", "--demos", "x", "--epochs", "1")):
        code, _, err = midle(*command, *s)
        assert code == 4 and why in err and "fix: `midle untag x` and tag again" in err, err
        assert "private" not in err and "x" * 50 not in err and "a" * 70 not in err and len(err.strip().splitlines()) == 1
    code, listed, _ = midle("ls", *s)
    assert code == 0 and {r["id"] for r in listed["artifacts"]} == {i for i in ids.values()}
    code, out, _ = midle("verify", *s)
    assert code == 4 and [p for p in out["problems"] if "tags/x" in p] == [next(p for p in out["problems"] if why in p)]
    code, out, err = midle("untag", "x", *s)
    assert code == 0 and out["kind"] is None and not os.path.lexists(path)
    assert midle("verify", *s)[0] == 0


def test_a_tag_of_a_folder_the_store_does_not_hold_is_refused(tagged, tmp_path: Path) -> None:
    store, ids = tagged
    other = tmp_path / "other" / ids["fit"]
    shutil.copytree(store / "model" / ids["fit"], other)
    code, _, err = midle("tag", "copied", str(other), "--store", str(tmp_path / "fresh"))
    assert code == 4 and f"is model {ids['fit']}, which store" in err and "does not hold" in err and "nothing was tagged" in err
    assert not (tmp_path / "fresh" / "tags").exists()
    code, out, _ = midle("tag", "copied", str(other), "--store", str(store))  # the store's own copy: the tag names it
    assert code == 0 and out["id"] == ids["fit"]


def test_gc_names_each_tag_that_keeps_nothing(tagged) -> None:
    store, _ = tagged
    (store / "tags").mkdir(exist_ok=True)
    (store / "tags" / "gone").write_text(f"model {'0' * 16}\n")
    os.mkfifo(store / "tags" / "pipe")
    result = CliRunner().invoke(app, ["gc", "--dry-run", "--store", str(store)], catch_exceptions=False)
    warnings = [line for line in result.stderr.splitlines() if line.startswith("midle: warning: ")]
    assert result.exit_code == 0 and len(warnings) == 2, result.stderr
    assert "tags/pipe is a FIFO" in warnings[0] and "tag 'gone' names model 0000000000000000, which is not in the store, so it keeps" \
        " nothing; fix: `midle untag gone`" in warnings[1]
