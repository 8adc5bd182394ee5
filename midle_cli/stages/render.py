"""`midle render`: pictures of one robot-arm episode of a demos or evaluation artifact.

A PNG is a strip of evenly spaced frames; a GIF has one frame per step at the task's rate. The
episode's end-effector path comes from the artifact (demos: observation.state, then the last
observation.next_state; evaluation: steps.parquet's x and goal columns), the arm is posed at each
point and drawn offscreen. The picture is rendered in memory first and written to a temporary
file that is renamed into place, so a failure leaves no file behind.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow.compute as pc

from midle_cli.artifacts import Artifact, Store, evaluation_io, inspect
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.stages.common import holds_inputs
from midle_cli.tasks.robot_arm import RobotArm

FORMATS = (".png", ".gif")


@dataclass(frozen=True)
class RenderRequest:
    """What to draw and where."""

    ref: str
    """Artifact id, unique prefix, folder, or 'latest' (with kind)."""
    episode: int = 0
    """Episode index (demos: episode_index; evaluation: episode)."""
    out: Path | None = None
    """Output file (.png strip or .gif animation); default <kind>-<id>-episode<N>.png."""
    kind: str | None = None
    """Artifact kind to look in (demos or evaluation); default: whichever the ref names."""
    baseline: str | None = None
    """Evaluation only: the baseline whose episode to draw (needed when there are several)."""
    seed: int | None = None
    """Evaluation only: the seed (needed when there are several)."""
    frames: int = 6
    """Pictures in a PNG strip."""
    width: int = 320
    """Pixels per picture, across."""
    height: int = 240
    """Pixels per picture, down."""
    force: bool = False
    """Overwrite an existing output file."""


class Episode(NamedTuple):
    """One episode's end-effector path and goals, and the task that made it."""

    task: RobotArm
    x: np.ndarray  # (T + 1, 3) end-effector positions
    goal: np.ndarray  # (T + 1, 3) the goal at each position


@holds_inputs
def run(request: RenderRequest, store: Store) -> dict[str, Any]:
    """Render the episode and write the picture; returns where and what was drawn."""
    out = _check_request(request)
    art = inspect.find_any(store, request.ref, request.kind)
    if art.kind not in ("demos", "evaluation"):
        raise UsageError(f"render draws demos or evaluation artifacts; {art.id} is a {art.kind} artifact")
    episode = _demos_episode(art, request) if art.kind == "demos" else _evaluation_episode(store, art, request)
    out = out or Path(f"{art.kind}-{art.id[:12]}-episode{request.episode}.png")
    if out.exists() and not request.force:
        raise UsageError(f"{out} already exists; fix: --force to overwrite it, or another --out")
    images = _pictures(episode, request, out.suffix.lower())
    _write(images, out, episode.task.dt)
    return {"out": str(out), "artifact": {"kind": art.kind, "id": art.id}, "episode": request.episode,
            "steps": len(episode.x) - 1, "images": len(images)}


def _check_request(request: RenderRequest) -> Path | None:
    problems = []
    if request.out is not None and request.out.suffix.lower() not in FORMATS:
        problems.append(f"--out must end in .png or .gif, got '{request.out.name}'")
    elif request.out is not None and not request.out.parent.is_dir():
        folder = request.out.parent
        state = "is a file, not a folder" if folder.exists() else "does not exist"
        problems.append(f"--out folder {folder} {state}; fix: create it (mkdir -p {folder}) or give another --out")
    if request.episode < 0:
        problems.append(f"--episode must be >= 0, got {request.episode}")
    if request.frames < 1:
        problems.append(f"--frames must be >= 1, got {request.frames}")
    if not (16 <= request.width <= 1280 and 16 <= request.height <= 960):
        problems.append(f"picture size must be 16..1280 x 16..960 pixels, got {request.width} x {request.height}")
    if problems:
        raise UsageError("; ".join(problems))
    return request.out


def _arm_task(values: dict[str, Any], source: str) -> RobotArm:
    name = values.get("name")
    if name != RobotArm.name:
        raise UsageError(f"render draws the robot-arm task; {source} is task {name}")
    task = TaskRecord.from_json(values, source).build()
    assert isinstance(task, RobotArm)
    return task


def _demos_episode(art: Artifact, request: RenderRequest) -> Episode:
    data = demos_io.read(art.path)
    task = _arm_task(dict(data.midle.get("task", {})), f"demos {art.id}")
    rows = np.flatnonzero(data.frames["episode_index"] == request.episode)
    if len(rows) == 0:
        raise UsageError(f"demos {art.id} has no episode {request.episode} (episodes 0..{data.num_episodes - 1}); fix: --episode 0")
    x = data.frames["observation.state"][rows].astype(np.float64)
    goal = data.frames["observation.goal"][rows].astype(np.float64)
    last = data.frames["observation.next_state"][rows[-1]].astype(np.float64)
    return Episode(task, np.vstack([x, last]), np.vstack([goal, goal[-1:]]))


def _evaluation_episode(store: Store, art: Artifact, request: RenderRequest) -> Episode:
    problems = store.verify(art, check_lineage=False)
    if problems:
        raise ArtifactError(problems[0])
    steps, info = evaluation_io.read_steps(art.path, ["baseline", "seed", "episode", "t", "x", "goal"])
    task = _arm_task(dict(info.get("task", {})), f"evaluation {art.id}")
    baseline = _pick(steps.column("baseline").to_pylist(), request.baseline, "--baseline", art.id)
    steps = steps.filter(pc.equal(steps["baseline"], baseline))
    seed = _pick(steps.column("seed").to_pylist(), request.seed, "--seed", art.id)
    steps = steps.filter(pc.and_(pc.equal(steps["seed"], seed), pc.equal(steps["episode"], request.episode)))
    if steps.num_rows == 0:
        raise UsageError(f"evaluation {art.id} has no episode {request.episode} for baseline {baseline}, seed {seed}; fix: --episode 0")
    steps = steps.sort_by("t")
    x = np.array(steps.column("x").to_pylist(), dtype=np.float64)
    goal = np.array(steps.column("goal").to_pylist(), dtype=np.float64)
    return Episode(task, x, goal)


def _pick(values: list[Any], wanted: Any, option: str, aid: str) -> Any:
    choices = sorted(set(values))
    if wanted is None:
        if len(choices) > 1:
            listed = ", ".join(map(str, choices))
            raise UsageError(f"evaluation {aid} holds several values for {option} ({listed}); fix: {option} {choices[0]}")
        return choices[0]
    if wanted not in choices:
        raise UsageError(f"evaluation {aid} has no {option} {wanted}; it holds {', '.join(map(str, choices))}")
    return wanted


def _pictures(episode: Episode, request: RenderRequest, suffix: str) -> list[np.ndarray]:
    from midle_cli.physics import render as painter

    if suffix == ".gif":
        steps = list(range(len(episode.x)))
        return painter.render_frames(episode.task, episode.x, episode.goal, steps, request.width, request.height)
    return [painter.frame_strip(episode.task, episode.x, episode.goal, request.frames, request.width, request.height)]


def _write(images: list[np.ndarray], out: Path, dt: float) -> None:
    from PIL import Image

    pictures = [Image.fromarray(image) for image in images]
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        if out.suffix.lower() == ".gif":
            pictures[0].save(tmp, format="GIF", save_all=True, append_images=pictures[1:], duration=round(dt * 1000), loop=0)
        else:
            pictures[0].save(tmp, format="PNG")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except OSError as exc:
        raise UsageError(f"cannot write {out} ({exc}); fix: give a writable --out") from None
    finally:
        tmp.unlink(missing_ok=True)
