"""Executed end-effector paths of the arm in the horizontal plane, and a rendered frame strip.

Paths are drawn in the x-y plane (the diamond of goals lies in it), each coloured by time along a
single colour map with a colour bar, the goal path dashed; one panel per baseline or strategy,
its title in that baseline's colour. The frame strip poses the MuJoCo arm along one episode
(``midle_cli.physics.render``); where no OpenGL backend works it is left out with one line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize

from midle_cli.errors import MidleError
from midle_cli.reporting.figures import FigureFile, new_figure, save
from midle_cli.tasks import Task
from midle_cli.tasks.robot_arm import RobotArm

CMAP = "viridis"


@dataclass(frozen=True)
class Path2D:
    """One executed episode: positions (T, 3) and the goal at each step (T, 3)."""

    label: str
    x: np.ndarray
    goal: np.ndarray


def goal_path(task: Task | None, paths: list[Path2D]) -> np.ndarray:
    """(K, 2) the dashed goal path: the arm's diamond closed, else the goals in the order they were first shown."""
    if isinstance(task, RobotArm):
        corners = task.goals().numpy()[:, :2]
        return np.vstack([corners, corners[:1]])
    goals = np.vstack([p.goal[:, :2] for p in paths])
    _, first = np.unique(goals.round(9), axis=0, return_index=True)
    return goals[np.sort(first)]


def _draw(ax: Axes, paths: list[Path2D], dt: float, norm: Normalize, goals: np.ndarray) -> LineCollection | None:
    line = None
    for p in paths:
        xy = p.x[:, :2]
        segments = list(np.stack([xy[:-1], xy[1:]], axis=1))
        line = LineCollection(segments, cmap=CMAP, norm=norm, lw=1.6)
        line.set_array(np.arange(len(segments)) * dt)
        ax.add_collection(line)
        ax.plot(*xy[0], marker="o", ms=3, color="black")
    ax.plot(goals[:, 0], goals[:, 1], ls="--", color="black", lw=1.0, label="goal path")
    ax.autoscale()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    return line


def trajectory_figure(panels: dict[str, list[Path2D]], colours: dict[str, str], task: Task | None, dt: float, what: str, name: str,
                      folder: Path, dpi: int) -> FigureFile:
    """One panel per baseline/strategy of executed x-y paths coloured by time, goal path dashed."""
    steps = max(len(p.x) for paths in panels.values() for p in paths)
    norm = Normalize(0.0, max(steps - 1, 1) * dt)
    fig = new_figure(4.0 * len(panels) + 0.8, 4.0)
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    line = None
    for ax, (label, paths) in zip(axes, panels.items()):
        line = _draw(ax, paths, dt, norm, goal_path(task, paths)) or line
        ax.set_title(f"{label} ({len(paths)} episodes)", color=colours.get(label, "black"))
    axes[0].legend(frameon=False, fontsize=8, loc="upper right")
    if line is not None:
        fig.colorbar(line, ax=list(axes), label="time (s)", shrink=0.85)
    shown = "; ".join(f"{label}: {', '.join(p.label for p in paths)}" for label, paths in panels.items())
    caption = (f"Executed end-effector paths x_t in the horizontal x-y plane (m), {what}; each path is coloured by time "
               f"(colour bar, s) and starts at the black dot; dashed: the goal path"
               f"{' (the diamond of goals, traced counter-clockwise)' if isinstance(task, RobotArm) else ''}. "
               f"Panels: {', '.join(panels)}. Episodes: {shown}.")
    return save(fig, folder, name, f"Executed trajectories ({', '.join(panels)})", caption, dpi)


def strip_figure(task: RobotArm, path: Path2D, folder: Path) -> tuple[FigureFile | None, str | None]:
    """A rendered strip of six arm pictures along one episode, or (None, the one-line reason it failed)."""
    try:
        from PIL import Image

        from midle_cli.physics.render import frame_strip

        strip = frame_strip(task, path.x, path.goal, frames=6, width=240, height=180)
        out = folder / "figures"
        out.mkdir(parents=True, exist_ok=True)
        Image.fromarray(strip).save(out / "arm_strip.png", format="PNG")
    except (MidleError, ImportError, OSError, RuntimeError, ValueError) as exc:
        reason = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        return None, f"The arm frame strip was not rendered: {reason}"
    caption = (f"The MuJoCo 7-DOF arm posed along {path.label} at six evenly spaced steps (time in each picture's corner): "
               "blue, the end-effector path so far; orange, the current goal.")
    return FigureFile("figures/arm_strip.png", "Rendered arm episode", caption), None
