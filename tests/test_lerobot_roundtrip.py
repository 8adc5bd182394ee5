"""Every demos artifact kind midle writes loads with LeRobot's own LeRobotDataset (lerobot 0.4.4), in its own environment.

lerobot 0.4.4 declares torch < 2.11 and this project pins torch 2.13.0, so LeRobot runs in the environment `make lerobot-env`
builds (the project's torch seen through a .pth file, lerobot installed with --no-deps): the test builds it when it is
missing and is skipped, with the reason, only when it cannot be installed here. The datasets: simulated lander (its command
has one entry, which LeRobot stores as a scalar), arm and goal influence, and ingested logs (the bundled CSV study and LeRobot
example, and the G1 set where ../shared/data holds it, 3 of its episodes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_ingest_lerobot import G1

from midle_cli.artifacts import demos as demos_io

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-lerobot"
EXAMPLES = ROOT / "data/examples"


@pytest.fixture(scope="module")
def lerobot_python() -> Path:
    python = VENV / "bin/python"
    if not (VENV / ".installed").is_file():
        done = subprocess.run(["make", "lerobot-env", f"BASE_PY={sys.executable}"], cwd=ROOT, capture_output=True, text=True, timeout=1500)
        if done.returncode != 0:
            tail = " ".join((done.stderr or done.stdout).strip().splitlines()[-3:])[:400]
            pytest.skip(f"lerobot's environment cannot be installed here (make lerobot-env: {tail})")
    return python


def _made(cli, *args: str) -> Path:
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.stderr
    return Path(json.loads(result.stdout)["artifact"]["path"])


@pytest.mark.slow  # about 40 s: a second Python with lerobot loads four datasets (make test-slow builds its environment)
def test_lerobot_loads_the_lander_arm_goal_influence_and_ingested_demos(cli, tmp_path, lerobot_python) -> None:
    s = ("--store", str(tmp_path / "store"))
    folders = {task: _made(cli, "simulate", "--task", task, "--episodes", "3", "--steps", "6", *s)
               for task in ("lunar-lander", "robot-arm", "goal-influence")}
    folders["csv"] = _made(cli, "ingest", str(EXAMPLES / "csv/arm_study.csv"), "--task", "robot-arm", "--mapping",
                           str(EXAMPLES / "csv/mapping.toml"), "--fps", "5", *s)
    folders["lerobot"] = _made(cli, "ingest", str(EXAMPLES / "lerobot/arm_v21"), "--task", "robot-arm", "--mapping",
                               str(EXAMPLES / "lerobot/mapping.toml"), *s)
    if (G1 / "meta/info.json").is_file():
        (tmp_path / "g1.toml").write_text('[signals]\nstate = ["observation.state[kRightShoulderPitch]", '
                                          '"observation.state[kRightShoulderRoll]", "observation.state[kRightElbow]"]\n'
                                          'command = ["action[kRightShoulderPitch]", "action[kRightShoulderRoll]", "action[kRightElbow]"]\n')
        folders["g1"] = _made(cli, "ingest", str(G1), "--task", "robot-arm", "--mapping", str(tmp_path / "g1.toml"), "--episodes", "0:3", *s)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    done = subprocess.run([str(lerobot_python), str(ROOT / "tests/lerobot_load.py"), *map(str, folders.values())], capture_output=True,
                          text=True, timeout=900, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    loaded = {Path(r["folder"]): r for r in map(json.loads, done.stdout.splitlines())}
    for name, folder in folders.items():
        got, ours = loaded[folder], demos_io.read(folder)
        assert got["ok"], (name, got.get("error"))
        assert (got["frames"], got["episodes"], got["fps"]) == (ours.num_frames, ours.num_episodes, ours.fps), name
        assert np.allclose(got["first"]["observation.state"], ours.frames["observation.state"][0], atol=1e-6), name
        assert np.allclose(np.reshape(got["first"]["action"], -1), ours.frames["action"][0], atol=1e-6), name
        assert got["last_episode"] == ours.num_episodes - 1
    lander = loaded[folders["lunar-lander"]]
    assert lander["shapes"]["action"] == [] and lander["shapes"]["observation.state"] == [2]  # one entry: a scalar, as LeRobot's own
    if "g1" in folders:
        g1 = loaded[folders["g1"]]
        assert g1["robot_type"] == "Unitree_G1_Inspire" and g1["episodes"] == 3
        assert g1["names"]["observation.state"] == ["kRightShoulderPitch", "kRightShoulderRoll", "kRightElbow"]
        assert g1["task"] == "Pick up the yellow bottle on the table."
