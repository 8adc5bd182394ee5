"""`midle render` and the frame strip: pictures when a GL backend exists, clear errors when none does."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from midle_cli.artifacts import Store
from midle_cli.errors import EXIT_USAGE, RenderBackendError
from midle_cli.tasks.robot_arm import RobotArm

SMALL = ("--task", "robot-arm", "--episodes", "2", "--steps", "5")


def gl_available() -> bool:
    try:
        from midle_cli.physics.render import ArmPainter

        ArmPainter(RobotArm(), 32, 32).close()
    except RenderBackendError:
        return False
    return True


needs_gl = pytest.mark.skipif(not gl_available(), reason="no offscreen OpenGL backend (MUJOCO_GL=egl or osmesa) here")


def demos_id(cli, store: Path, *extra: str) -> str:
    return json.loads(cli("simulate", *SMALL, *extra, "--store", str(store), "--json").stdout)["artifact"]["id"]


def evaluation(store: Path) -> str:
    """A small evaluation artifact: two baselines, one seed, one episode of a square path."""
    s = Store(store)
    x = [[0.5 + 0.1 * np.cos(k), 0.1 * np.sin(k), 0.2] for k in range(4)]
    rows = {"baseline": [], "seed": [], "episode": [], "t": [], "x": [], "goal": []}
    for baseline in ("active-teach", "passive-learn"):
        for t, point in enumerate(x):
            for key, value in zip(rows, (baseline, 3, 0, t, point, [0.65, 0.0, 0.2])):
                rows[key].append(value)
    task = {"name": "robot-arm", **{k: v for k, v in vars(RobotArm()).items()}}
    with s.writer("evaluation", "e" * 16) as folder:
        pq.write_table(pa.table(rows), folder / "steps.parquet")
        (folder / "info.json").write_text(json.dumps({"task": task, "physics": "mujoco"}))
        s.publish(folder, kind="evaluation", id="e" * 16, stage="evaluate", config={}, inputs=[], seed=3, summary={})
    return "e" * 16


@needs_gl
def test_frame_strip_is_an_image_of_the_arm() -> None:
    from midle_cli.physics.render import frame_strip

    task = RobotArm()
    x = np.array([[0.5, 0.0, 0.2], [0.6, 0.05, 0.2], [0.65, 0.0, 0.2]])
    strip = frame_strip(task, x, np.repeat(task.goals().numpy()[:1], 3, axis=0), frames=3, width=64, height=48)
    assert strip.shape == (48, 3 * 64 + 2 * 4, 3) and strip.dtype == np.uint8
    first, last = strip[:, :64].astype(int), strip[:, -64:].astype(int)
    assert strip.std() > 10 and np.abs(first - last).mean() > 0.5  # a scene, and the arm moved


@needs_gl
def test_render_demos_png_and_gif(cli, store: Path, tmp_path: Path) -> None:
    from PIL import Image

    aid = demos_id(cli, store, "--physics", "mujoco")
    png, gif = tmp_path / "strip.png", tmp_path / "arm.gif"
    result = cli("render", aid, "--episode", "1", "--out", str(png), "--frames", "3", "--width", "64", "--height", "48",
                 "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    assert json.loads(result.stdout)["images"] == 1 and Image.open(png).size == (3 * 64 + 8, 48)
    assert cli("render", aid, "--out", str(gif), "--width", "64", "--height", "48", "--store", str(store)).exit_code == 0
    assert Image.open(gif).n_frames == 6  # 5 steps: 6 positions
    again = cli("render", aid, "--out", str(gif), "--store", str(store))
    assert again.exit_code == EXIT_USAGE and "already exists; fix: --force" in again.stderr


@needs_gl
def test_render_evaluation_episode_needs_the_baseline(cli, store: Path, tmp_path: Path) -> None:
    aid = evaluation(store)
    out = tmp_path / "eval.png"
    result = cli("render", aid, "--out", str(out), "--store", str(store))
    assert result.exit_code == EXIT_USAGE and "several values for --baseline (active-teach, passive-learn)" in result.stderr
    result = cli("render", aid, "--baseline", "passive-learn", "--seed", "3", "--out", str(out), "--width", "64", "--height", "48",
                 "--store", str(store))
    assert result.exit_code == 0, result.stderr
    assert out.exists()


def test_render_refuses_other_tasks_and_bad_options(cli, store: Path, tmp_path: Path) -> None:
    aid = json.loads(cli("simulate", "--episodes", "2", "--steps", "3", "--store", str(store), "--json").stdout)["artifact"]["id"]
    result = cli("render", aid, "--out", str(tmp_path / "x.png"), "--store", str(store))
    assert result.exit_code == EXIT_USAGE and "render draws the robot-arm task" in result.stderr
    result = cli("render", aid, "--out", str(tmp_path / "x.jpg"), "--store", str(store))
    assert result.exit_code == EXIT_USAGE and "--out must end in .png or .gif" in result.stderr
    arm = demos_id(cli, store)
    result = cli("render", arm, "--episode", "7", "--out", str(tmp_path / "x.png"), "--store", str(store))
    assert result.exit_code == EXIT_USAGE and "has no episode 7 (episodes 0..1)" in result.stderr
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob(".*tmp"))


def test_render_to_a_folder_that_does_not_exist_is_a_usage_error_before_drawing(cli, store: Path, tmp_path: Path) -> None:
    arm = demos_id(cli, store)
    result = cli("render", arm, "--out", str(tmp_path / "missing" / "x.png"), "--store", str(store))
    assert result.exit_code == EXIT_USAGE and len(result.stderr.splitlines()) == 1
    assert f"--out folder {tmp_path / 'missing'} does not exist; fix: create it" in result.stderr
    (tmp_path / "file").write_text("")
    result = cli("render", arm, "--out", str(tmp_path / "file" / "x.png"), "--store", str(store))
    assert result.exit_code == EXIT_USAGE and "is a file, not a folder" in result.stderr


@pytest.mark.parametrize("backend, needs", [pytest.param("glfw", "a display", marks=pytest.mark.slow),
                                           ("nosuchgl", "is not an offscreen backend")])
def test_render_without_a_gl_backend_is_one_clear_line(cli, store: Path, tmp_path: Path, backend: str, needs: str) -> None:
    aid = demos_id(cli, store)
    out = tmp_path / "none.png"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MUJOCO_GL"] = backend
    code = "from midle_cli.cli import main; main()"
    proc = subprocess.run([sys.executable, "-c", code, "render", aid, "--out", str(out), "--store", str(store)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == EXIT_USAGE, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("midle: error:") and needs in last and f"MUJOCO_GL={backend}" in last.replace("'", "")
    assert not out.exists() and not list(tmp_path.glob(".*tmp"))
