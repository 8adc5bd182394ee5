"""`midle simulate --physics mujoco` through the CLI: a standard demos artifact, its id, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from conftest import snapshot

from midle_cli.artifacts import demos as demos_io
from midle_cli.errors import EXIT_INVALID_INPUT, EXIT_USAGE
from midle_cli.physics import control
from midle_cli.physics.arm import ArmSpec

SMALL = ("--task", "robot-arm", "--episodes", "3", "--steps", "6")


def test_mujoco_demos_are_a_standard_robot_arm_demos_artifact(cli, store: Path) -> None:
    out = json.loads(cli("simulate", *SMALL, "--physics", "mujoco", "--store", str(store), "--json").stdout)
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert data.midle["physics"] == "mujoco" and data.midle["task"]["name"] == "robot-arm"
    assert data.names["observation.state"] == ["x", "y", "z"] and data.frames["observation.state"].shape == (18, 3)
    x, x_next = data.frames["observation.state"], data.frames["observation.next_state"]
    same = data.frames["episode_index"][1:] == data.frames["episode_index"][:-1]
    assert np.array_equal(x_next[:-1][same], x[1:][same])
    # the arm is not the linear model: x' differs from x + B*(u + sign(u) w*) by millimetres or more
    u = data.frames["action.executed"]
    linear = x + 0.4 * (u + np.sign(u) * np.array([-0.15, 0.0, 0.0]))
    assert 1e-3 < np.abs(x_next - linear).max() < 0.15  # the executed command reaches 0.6 m/s, 0.12 m a step
    linear_out = json.loads(cli("simulate", *SMALL, "--store", str(store), "--json").stdout)
    assert linear_out["artifact"]["id"] != out["artifact"]["id"]
    again = json.loads(cli("simulate", *SMALL, "--physics", "mujoco", "--store", str(store), "--json").stdout)
    assert again["up_to_date"] and again["artifact"]["id"] == out["artifact"]["id"]


def test_physics_is_a_config_value(cli) -> None:
    shown = json.loads(cli("config", "show", "--task", "robot-arm", "--set", "simulate.physics=mujoco", "--json").stdout)
    assert shown["simulate"]["physics"] == "mujoco"
    assert json.loads(cli("config", "show", "--json").stdout)["simulate"]["physics"] == "linear"


def test_mujoco_for_a_task_without_a_physical_model_is_a_usage_error(cli, store: Path) -> None:
    result = cli("simulate", "--task", "lunar-lander", "--physics", "mujoco", "--store", str(store))
    assert result.exit_code == EXIT_USAGE
    assert "task lunar-lander has no physical model" in result.stderr and "tasks with one: robot-arm" in result.stderr
    result = cli("simulate", "--task", "robot-arm", "--physics", "bullet", "--store", str(store))
    assert result.exit_code == EXIT_USAGE and "valid physics: linear, mujoco" in result.stderr
    assert snapshot(store) == {}


def test_unstable_simulation_exits_3_and_writes_nothing(cli, store: Path, monkeypatch) -> None:
    unstable = ArmSpec(timestep=0.02, substeps=1, kv=1e9, armature=1e-9, max_joint_speed=1e9)
    monkeypatch.setattr(control, "ArmSpec", lambda: unstable)
    result = cli("simulate", *SMALL, "--physics", "mujoco", "--store", str(store))
    assert result.exit_code == EXIT_INVALID_INPUT
    assert re.search(r"MuJoCo arm became unstable in episode \d+ at step 0", result.stderr) and len(result.stderr.splitlines()) == 1
    assert not (store / "demos").exists() or not any(p for p in (store / "demos").iterdir())


def test_mujoco_with_a_dt_that_is_not_a_whole_number_of_controller_updates_is_a_usage_error(cli, store: Path) -> None:
    result = cli("simulate", *SMALL, "--physics", "mujoco", "--set", "task.dt=0.03", "--store", str(store))
    assert result.exit_code == EXIT_USAGE and len(result.stderr.splitlines()) == 1
    assert "task.dt = 0.03 s is not a whole number of the MuJoCo arm's 0.02 s controller updates" in result.stderr
    assert "fix: --set task.dt=0.2" in result.stderr and snapshot(store) == {}
    out = json.loads(cli("simulate", *SMALL, "--physics", "mujoco", "--set", "task.dt=0.06", "--store", str(store), "--json").stdout)
    assert out["fps"] == round(1 / 0.06, 9)
