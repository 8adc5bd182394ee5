"""Small study files and stores shared by the pipeline, gc, cron and fault tests."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest
from studies import FULL, Chain, tiny, write_study
from typer.testing import CliRunner

from midle_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
CSV = ROOT / "data/examples/csv"


LANDER = {"name": "lunar-lander", "steps": 8}
"""The lunar lander of 8 steps per episode, the miniature studies' task."""


def small_chain(stages: Sequence[str] = FULL, epochs: int = 2) -> Chain:
    """The lunar lander in miniature: 10 demos x 8 steps, 2 epochs, 512 PPO steps (2 updates), 2 seeds x 3 episodes.

    Every stage's table is written whichever ``stages`` run, so a shorter chain's simulate and fit are the full chain's.
    """
    return Chain("lander", stages, task=LANDER, seed=0, settings=tiny()).set(
        simulate={"episodes": 10}, fit={"epochs": epochs}, teach={"timesteps": 512}, evaluate={"episodes": 3})


def small_study(folder: Path, stages: Sequence[str] = FULL, epochs: int = 2) -> Path:
    """Write the miniature lunar-lander study file (study "small") into ``folder``."""
    return write_study(folder, [small_chain(stages, epochs)], name="small")


def retrain_study(folder: Path, watch: Path) -> Path:
    """Write the cron study (watching ``watch``) into ``folder``: ingest the new, fine-tune f_phi, teach, evaluate."""
    stages = ("ingest", "fit", "teach", "evaluate", "report")
    arm = Chain("arm", stages, task="robot-arm", watch_dir=watch, init_from="latest", baselines=["active-teach"],
                settings=tiny(*stages))
    arm = arm.set(ingest={"mapping": CSV / "mapping.toml", "fps": 5}, fit={"epochs": 2},
                  evaluate={"learner": "prediction-error", "seeds": 1})
    return write_study(folder, [arm], name="retrain", file="retrain.toml")


def second_log(path: Path) -> Path:
    """Another session in the example CSV's layout (participants P11, P12): new content, same mapping."""
    text = (CSV / "arm_study.csv").read_text()
    path.write_text(text.replace(",P01", ",P11").replace(",P02", ",P12"))
    return path


def midle(*args: str) -> tuple[int, dict, str]:
    """Run `midle ARGS --json` in-process: (exit code, the JSON object or {}, stderr)."""
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    return result.exit_code, json.loads(result.stdout) if result.stdout.strip() else {}, result.stderr


def spawn(*args: str, log: Path | None = None) -> subprocess.Popen:
    """`python -m midle_cli ARGS` as a separate process (stdout and stderr captured, or stderr into ``log``)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    err = open(log, "w") if log else subprocess.PIPE  # noqa: SIM115 - closed by the child's exit
    return subprocess.Popen([sys.executable, "-m", "midle_cli", *args], env=env, stdout=subprocess.PIPE, stderr=err, text=True)


def copy_store(source: Path, target: Path) -> Path:
    """A private copy of a store (tests that damage or prune it)."""
    shutil.copytree(source, target)
    return target


@pytest.fixture(scope="session")
def study_store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """The miniature study run once by `midle pipeline`: (study file, store, the run's JSON)."""
    folder = tmp_path_factory.mktemp("pipeline")
    study, store = small_study(folder), folder / "store"
    code, out, err = midle("pipeline", "--config", str(study), "--store", str(store))
    assert code == 0, err
    return study, store, out
