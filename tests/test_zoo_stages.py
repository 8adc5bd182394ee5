"""Each zoo family through every stage that runs a simulated learner, on the lander and the arm, through the CLI.

simulate --learner X; teach --baseline oracle with PPO through the true learner and with the
planner through the true learner's own step (adam where the record says differentiable, cem
otherwise, and a usage error for adam where not); evaluate (the oracle's rollouts against X);
simulate --policy. The default suite runs each family on one task, `make test-slow` on the other.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from midle_cli.artifacts import demos as demos_io
from midle_cli.cli import app
from midle_cli.learners import Learner, learner_config
from midle_cli.tasks import TASKS
from midle_cli.tasks.base import ZOO

TINY_TEACH = ("--timesteps", "128", "--n-envs", "4", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64")
TINY_PLAN = ("--planner", "mpc", "--set", "teach.mpc.horizon=2", "--set", "teach.mpc.iterations=2", "--set", "teach.mpc.samples=4",
             "--set", "teach.mpc.elites=2")
TINY_EVAL = ("--seeds", "1", "--episodes", "2", "--workers", "1")
FAST = [(name, ("lunar-lander", "robot-arm")[i % 2]) for i, name in enumerate(ZOO)]
"""Each family once, the tasks alternating; the other task of each is a slow test."""
SLOW = [(name, ("robot-arm", "lunar-lander")[i % 2]) for i, name in enumerate(ZOO)]


def midle(*args: str) -> dict:
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def chain(name: str, task_name: str, root: Path) -> None:
    """Run the family through simulate, fit, both oracles, evaluate and simulate --policy, checking each recorded the family."""
    s = ("--store", str(root / "store"))
    demos = midle("simulate", "--task", task_name, "--learner", name, "--episodes", "4", "--steps", "6", *s)
    assert demos["learner"] == name
    info = demos_io.read_info(Path(demos["artifact"]["path"]))["midle"]
    task = TASKS[task_name]().replace(steps=6)
    assert info["learner"] == learner_config(task, name).to_json()
    midle("fit", "--epochs", "1", "--set", "fit.response_episodes=0", *s)
    ppo = midle("teach", "--baseline", "oracle", *TINY_TEACH, *s)
    method = "adam" if Learner(task, learner_config(task, name)).differentiable else "cem"
    plan = midle("teach", "--baseline", "oracle", *TINY_PLAN, "--set", f"teach.mpc.method={method}", *s)
    for policy in (ppo, plan):
        assert json.loads((Path(policy["artifact"]["path"]) / "policy.json").read_text())["learner"]["name"] == name
        out = midle("evaluate", "--policy", policy["artifact"]["id"], *TINY_EVAL, *s)
        folder = Path(out["artifact"]["path"])
        assert json.loads((folder / "info.json").read_text())["learner"]["name"] == name
        steps = pd.read_parquet(folder / "steps.parquet")
        assert set(steps.baseline) == {"oracle", "passive-learn", "random"} and np.isfinite(np.stack(steps.theta)).all()
    rolled = midle("simulate", "--policy", ppo["artifact"]["id"], "--learner", name, "--episodes", "2", *s)
    assert rolled["learner"] == name and rolled["policy"] == ppo["artifact"]["id"]
    if method == "cem":  # the record says its step has no usable derivative: adam is refused with the reason
        refused = CliRunner().invoke(app, ["teach", "--baseline", "oracle", *TINY_PLAN, "--set", "teach.mpc.method=adam", *s])
        assert refused.exit_code == 2
        assert f"teach.mpc.method=adam cannot plan through the {name} learner" in refused.stderr
        assert "fix: --set teach.mpc.method=cem" in refused.stderr


@pytest.mark.parametrize(("name", "task_name"), FAST)
def test_a_zoo_family_runs_through_every_stage(name: str, task_name: str, tmp_path: Path) -> None:
    chain(name, task_name, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "task_name"), SLOW)
def test_a_zoo_family_runs_through_every_stage_on_its_other_task(name: str, task_name: str, tmp_path: Path) -> None:
    chain(name, task_name, tmp_path)
