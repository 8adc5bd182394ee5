"""Small study files and stores shared by the pipeline, gc, cron and fault tests."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from midle_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
CSV = ROOT / "data/examples/csv"


def stage_tables(*, episodes: int | None = 8, epochs: int = 1, timesteps: int = 256, n_steps: int = 32) -> str:
    """A chain's simulate, fit and teach tables at test sizes: PPO in 8 envs, batches of 64 (``episodes=None``: no simulate table)."""
    simulate = "" if episodes is None else f"[chain.simulate]\nepisodes = {episodes}\n"
    return (f"{simulate}[chain.fit]\nepochs = {epochs}\n"
            f"[chain.teach]\ntimesteps = {timesteps}\nn_envs = 8\nn_steps = {n_steps}\nbatch_size = 64\n")


# the lunar lander in miniature: 10 demos x 8 steps, 2 epochs, 512 PPO steps, 2 seeds x 3 episodes
SMALL = """
[study]
name = "small"

[[chain]]
name = "lander"
stages = {stages}
task = {{ name = "lunar-lander", steps = 8 }}
seed = 0
{tables}[chain.evaluate]
seeds = 2
episodes = 3
workers = 1
[chain.report]
formats = ["json"]
"""
FULL = '["simulate", "fit", "teach", "evaluate", "report"]'

# the cron chain on the example CSV logs: ingest what is new, fine-tune f_phi, teach, evaluate, report
RETRAIN = """
[study]
name = "retrain"

[[chain]]
name = "arm"
stages = ["ingest", "fit", "teach", "evaluate", "report"]
task = "robot-arm"
watch_dir = "{watch}"
init_from = "latest"
baselines = ["active-teach"]
[chain.ingest]
mapping = "{mapping}"
fps = 5
{tables}[chain.evaluate]
learner = "prediction-error"
seeds = 1
episodes = 2
workers = 1
[chain.report]
formats = ["json"]
"""


def small_text(stages: str = FULL, epochs: int = 2) -> str:
    """The miniature lunar-lander study's text."""
    return SMALL.format(stages=stages, tables=stage_tables(episodes=10, epochs=epochs, timesteps=512))


def small_study(folder: Path, stages: str = FULL, epochs: int = 2) -> Path:
    """Write the miniature lunar-lander study file into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.toml"
    path.write_text(small_text(stages, epochs))
    return path


def retrain_study(folder: Path, watch: Path) -> Path:
    """Write the cron study (watching ``watch``) into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "retrain.toml"
    path.write_text(RETRAIN.format(watch=watch, mapping=CSV / "mapping.toml", tables=stage_tables(episodes=None, epochs=2)))
    return path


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
