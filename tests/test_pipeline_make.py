"""The example Makefile (data/examples/Makefile): one target per stage, fed by id, and make re-runs only what changed."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pipeline_data import ROOT

from midle_cli.artifacts import Store

MAKEFILE = ROOT / "data/examples/Makefile"
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def make(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    midle = Path(sys.executable).with_name("midle")
    small = ["EPISODES=10", "STEPS=8", f"MIDLE={midle}", f"PYTHON={sys.executable}", f"STORE={tmp_path / 'store'}"]
    done = subprocess.run(["make", "-f", str(MAKEFILE), *small, *args], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done


def ran(done: subprocess.CompletedProcess) -> list[str]:
    """The midle stages a make run invoked, in order."""
    return [line.split()[1] for line in done.stdout.splitlines() if line.split()[:1] and line.split()[0].endswith("midle")]


@pytest.mark.slow  # over 10 s on 2 cores
def test_make_runs_each_stage_once_then_only_what_a_changed_setting_touches(tmp_path: Path) -> None:
    first = make(tmp_path, "model", "EPOCHS=1")
    assert ran(first) == ["simulate", "fit"]
    stamps = tmp_path / "store/make"
    demos, model = (json.loads((stamps / f"{n}.json").read_text()) for n in ("demos", "model"))
    st = Store(tmp_path / "store")
    assert st.find("model", model["artifact"]["id"]).manifest["inputs"][0]["id"] == demos["artifact"]["id"]  # fed by id

    assert ran(make(tmp_path, "model", "EPOCHS=1")) == []  # nothing changed: nothing runs
    demos_mtime = (stamps / "demos.json").stat().st_mtime_ns
    assert ran(make(tmp_path, "model", "EPOCHS=2")) == ["fit"]  # only fit's setting changed
    assert (stamps / "demos.json").stat().st_mtime_ns == demos_mtime and len(st.ids("model")) == 2
    assert json.loads((stamps / "model.json").read_text())["artifact"]["id"] != model["artifact"]["id"]


def test_a_failing_stage_leaves_no_stamp(tmp_path: Path) -> None:
    midle = Path(sys.executable).with_name("midle")
    args = ["make", "-f", str(MAKEFILE), "demos", "EPISODES=0", f"MIDLE={midle}", f"PYTHON={sys.executable}", f"STORE={tmp_path / 'store'}"]
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode != 0 and "simulate.episodes must be >= 1" in done.stderr
    assert not (tmp_path / "store/make/demos.json").exists()
