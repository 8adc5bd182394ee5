"""`midle pipeline --backend dask`: the study's ready steps as tasks of a 2-worker LocalCluster, the same artifacts as a local run."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
from pathlib import Path

import pytest
from pipeline_data import CSV, midle, small_chain
from studies import Chain, write_study

from midle_cli.pipeline import load
from midle_cli.pipeline.cluster import groups

# the default study's shape in miniature: a simulated chain to the report, and the example logs to a fitted model
LOGS = Chain("logs", ("ingest", "fit"), task="robot-arm", paths=[CSV / "arm_study.csv"],
             settings={"ingest": {"mapping": CSV / "mapping.toml", "fps": 5}, "fit": {"epochs": 2}})


def two_chains(folder: Path, logs: Chain = LOGS) -> Path:
    """Write the two-chain study (study "small") into ``folder``."""
    return write_study(folder, [small_chain(), logs], name="small")


needs_dask = pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="the dask extra is not installed")


def contents(store: Path) -> dict[str, tuple[list[tuple[str, str]], dict]]:
    """Every artifact of a store by kind/id: each file's path and the sha256 of its bytes, and its manifest's inputs and file list.

    The rest of a manifest says when and how it was made (the time, evaluate's backend and scheduler), which no id includes.
    """
    out = {}
    for manifest in sorted(store.glob("*/*/manifest.json")):
        m = json.loads(manifest.read_text())
        files = sorted((str(p.relative_to(manifest.parent)), hashlib.sha256(p.read_bytes()).hexdigest())
                       for p in manifest.parent.rglob("*") if p.is_file() and p != manifest)
        out[f"{m['kind']}/{m['id']}"] = (files, {k: m[k] for k in ("inputs", "files")})
    return out


def test_teach_steps_of_a_chain_form_one_group_and_the_rest_run_alone(tmp_path: Path) -> None:
    study = two_chains(tmp_path)
    lander, logs = load(study).chains
    assert groups(lander) == [["simulate"], ["fit"], ["teach active-teach", "teach oracle"], ["evaluate"], ["report"]]
    assert groups(logs) == [["ingest"], ["fit"]]


@pytest.mark.slow  # two whole studies, one on a LocalCluster: minutes on 2 cores
@needs_dask
def test_a_study_on_a_two_worker_local_cluster_makes_the_same_artifacts(tmp_path: Path) -> None:
    study = two_chains(tmp_path)
    code, here, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "local"))
    assert code == 0, err
    code, there, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "dask"), "--backend", "dask", "--workers", "2")
    assert code == 0, err
    steps = [(s["chain"], s["step"], s["id"], s["status"]) for s in there["steps"]]
    assert steps == [(s["chain"], s["step"], s["id"], s["status"]) for s in here["steps"]] and {s[3] for s in steps} == {"ran"}
    local, dask = contents(tmp_path / "local"), contents(tmp_path / "dask")
    assert dask.keys() == local.keys()  # the same artifacts, nothing more
    assert {k for k in local if dask[k] != local[k]} == set()  # and every file of each the same bytes
    again = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "dask"), "--backend", "dask", "--workers", "2")[1]
    assert again["up_to_date"] and [s["id"] for s in again["steps"]] == [s[2] for s in steps]


@pytest.mark.slow  # starts a LocalCluster of 2 workers
@needs_dask
def test_a_failing_step_on_the_cluster_stops_the_study_with_its_exit_code(tmp_path: Path) -> None:
    study = two_chains(tmp_path, dataclasses.replace(LOGS, paths=[f"/nonexistent/{CSV / 'arm_study.csv'}"]))
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "s"), "--backend", "dask", "--workers", "2")
    assert code == out["error"]["exit_code"] != 0 and out["error"]["chain"] == "logs" and out["error"]["stage"] == "ingest"
    assert "pipeline stopped at stage ingest of chain 'logs'" in err


@pytest.mark.parametrize(("args", "message"), [(["--backend", "spark"], "--backend must be local or dask"),
                                               (["--scheduler", "tcp://h:1"], "--scheduler needs --backend dask"),
                                               (["--backend", "dask", "--scheduler", "nowhere"], "is not a Dask scheduler address"),
                                               (["--backend", "dask", "--workers", "0"], "--workers must be >= 1")])
def test_bad_backend_options_are_usage_errors_before_anything_runs(tmp_path: Path, args: list[str], message: str) -> None:
    study = two_chains(tmp_path)
    code, _, err = midle("pipeline", "--config", str(study), "--store", str(tmp_path / "s"), *args)
    assert code == 2 and message in err and not (tmp_path / "s" / "demos").exists()
