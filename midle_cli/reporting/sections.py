"""One section of the report per input: its part of stats.json, its figures, and its notes.

Figures are drawn only when ``draw`` is set (a report of stats.json alone draws none); each is
written into ``folder/figures`` and named in stats.json with its caption.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from midle_cli.artifacts.demos import DemosData
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import MidleError
from midle_cli.model import FPhi, pad_episodes, score
from midle_cli.reporting import participants, realdata
from midle_cli.reporting.figures import COLOURS, STRATEGY_COLOURS, FigureFile, evaluation_figure, theta_tracks_figure, user_study_figure
from midle_cli.reporting.tables import EvaluationTables
from midle_cli.reporting.trajectories import Path2D, strip_figure, trajectory_figure
from midle_cli.tasks import Task
from midle_cli.tasks.robot_arm import RobotArm


class Drawing(Protocol):
    """The report settings the figures read (the report stage's config has them)."""

    @property
    def episodes(self) -> int:
        """Demos episodes drawn in the true-vs-predicted theta figure."""

    @property
    def trajectories(self) -> int:
        """Episodes per panel in the arm trajectory figures."""

    @property
    def strip(self) -> bool:
        """Whether to embed a rendered frame strip of an arm episode."""

    @property
    def dpi(self) -> int:
        """Resolution of the PNG figures."""


@dataclass
class Section:
    """A section's stats, figures and notes."""

    stats: dict[str, Any] | None = None
    figures: list[tuple[str, FigureFile]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def task_from(values: dict[str, Any], source: str, notes: list[str]) -> Task | None:
    """The task recorded in an artifact (name and constants), or None with a note when it cannot be rebuilt."""
    try:
        return TaskRecord.from_json(values, source).build()
    except MidleError as exc:
        notes.append(f"{source}: its task cannot be rebuilt ({exc}); figures that need the task's goals use the recorded goals")
        return None


def evaluation(ev: EvaluationTables, cfg: Drawing, folder: Path, draw: bool) -> Section:
    """Summary of an evaluation, its baselines-over-time figure, and for the arm the trajectories and a frame strip."""
    out = Section()
    learner = ev.info.get("learner") or {}
    per_seed = ev.episodes.groupby(["baseline", "seed"]).size()
    out.stats = {
        "id": ev.id, "task": ev.task, "family": ev.family, "learner": learner.get("name"), "physics": ev.info.get("physics"),
        "steps": int(ev.steps["t"].max()) + 1, "dt": ev.dt, "seeds": int(ev.episodes["seed"].nunique()),
        "episodes_per_seed": int(per_seed.max()), "baselines": ev.present, "missing_baselines": ev.missing,
        "unexpected_baselines": ev.unexpected, "summary": ev.summary(),
        "people": ev.info.get("people", "prior"),  # evaluate.people; evaluations before the setting: every person at theta_0
    }
    if ev.missing:
        out.notes.append(f"evaluation {ev.id} lacks the {ev.family} baseline(s) {', '.join(ev.missing)}; the report covers "
                         f"{', '.join(ev.present)}")
    if ev.unexpected:
        out.notes.append(f"evaluation {ev.id} holds baselines outside the {ev.family} family: {', '.join(ev.unexpected)}")
    single = [b for b in ev.present if len(ev.seeds(b)) < 2]
    if single:
        out.notes.append(f"one seed only for {', '.join(single)}: tests across seeds are not possible; fix: evaluate more seeds")
    out.notes += ev.consistency()
    if draw:
        out.figures.append(("evaluation", evaluation_figure(ev, folder, cfg.dpi)))
        if ev.task == RobotArm.name:
            _arm(ev, cfg, folder, out)
    return out


def _paths(ev: EvaluationTables, baseline: str, count: int) -> list[Path2D]:
    rows = ev.steps[ev.steps["baseline"] == baseline].sort_values(["seed", "episode", "t"])
    out = []
    for (seed, episode), group in rows.groupby(["seed", "episode"], sort=True):
        out.append(Path2D(f"seed {seed} episode {episode}", np.stack(group["x"].to_numpy()), np.stack(group["goal"].to_numpy())))
        if len(out) == count:
            break
    return out


def _arm(ev: EvaluationTables, cfg: Drawing, folder: Path, out: Section) -> None:
    task = task_from(dict(ev.info.get("task", {})), f"evaluation {ev.id}", out.notes)
    wanted: list[str] = [b for b in ("active-teach", "passive-learn") if b in ev.present]
    if len(wanted) < 2:
        out.notes.append(f"the trajectory figure compares active-teach with passive-learn; evaluation {ev.id} has only "
                         f"{', '.join(wanted) or 'neither'}")
    if not wanted:
        return
    panels: dict[str, list[Path2D]] = {b: _paths(ev, b, cfg.trajectories) for b in wanted}
    what = f"the first {cfg.trajectories} episodes (by seed, then episode) of each baseline in evaluation {ev.id}"
    out.figures.append(("evaluation", trajectory_figure(panels, COLOURS, task, ev.dt, what, "trajectories", folder, cfg.dpi)))
    if cfg.strip and isinstance(task, RobotArm):
        first = panels[wanted[0]][0]
        figure, failure = strip_figure(task, Path2D(f"{wanted[0]} {first.label}", first.x, first.goal), folder)
        if figure is not None:
            out.figures.append(("evaluation", figure))
        if failure:
            out.notes.append(failure)


def demos_stats(data: DemosData, aid: str) -> dict[str, Any]:
    """The demos section of stats.json."""
    return {"id": aid, "task": data.midle.get("task", {}).get("name"), "episodes": data.num_episodes, "frames": data.num_frames,
            "ground_truth": "learner.theta" in data.frames and data.frames["learner.theta"].shape[1] == len(data.midle["theta_names"])}


def theta_tracks(data: DemosData, aid: str, model: FPhi, meta: dict[str, Any], validation: list[int] | None,
                 cfg: Drawing, folder: Path) -> Section:
    """True vs predicted theta_t for a few episodes of demos with ground truth, predicted by the model."""
    out = Section()
    task = task_from(dict(meta["task"]), "the model", out.notes)
    if task is None or data.midle.get("task", {}).get("name") != task.name or list(meta["theta_names"]) != list(data.midle["theta_names"]):
        out.notes.append(f"demos {aid} ({data.midle.get('task', {}).get('name')}) are not of the model's task "
                         f"({meta['task']['name']}): no true-vs-predicted theta figure")
        return out
    index = {int(e): i for i, e in enumerate(data.episodes["episode_index"])}
    chosen = [index[e] for e in (validation or []) if e in index][: cfg.episodes]
    note = f"held-out validation episodes of demos {aid}"
    if not chosen:
        chosen, note = list(range(min(cfg.episodes, data.num_episodes))), f"episodes of demos {aid}"
    true, guess = predict_tracks(data, chosen, model, task)
    episodes = [int(data.episodes["episode_index"][i]) for i in chosen]
    out.figures.append(("demos", theta_tracks_figure(true, guess, episodes, list(meta["theta_names"]), data.fps,
                                                     f"{note} ({', '.join(map(str, episodes))})", folder, cfg.dpi)))
    return out


def predict_tracks(data: DemosData, chosen: list[int], model: FPhi, task: Task) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """True theta_t (T, d) and f_phi's prediction from the steps before t, for the episodes at positions ``chosen``."""
    starts, lengths = data.episodes["dataset_from_index"], data.episodes["length"]
    rows = np.concatenate([np.arange(starts[i], starts[i] + lengths[i]) for i in chosen])
    names = {"x": "observation.state", "u_h": "action", "x_next": "observation.next_state", "goal": "observation.goal",
             "theta": "learner.theta"}
    seq = pad_episodes({k: data.frames[c][rows] for k, c in names.items()}, [int(lengths[i]) for i in chosen])
    with torch.no_grad():
        predicted = score(model, task, seq).theta.numpy()
    assert seq.theta is not None
    true = [seq.theta[b, : int(lengths[i])].numpy() for b, i in enumerate(chosen)]
    return true, [predicted[b, : int(lengths[i])] for b, i in enumerate(chosen)]


def participants_section(data: DemosData, aid: str, model: FPhi, meta: dict[str, Any], cfg: Drawing,
                         folder: Path, draw: bool, heldout: list[int] | None = None) -> Section:
    """theta^_t per participant and condition, whether theta^ can be trusted, and the per-episode fit against a constant theta
    (demos without truth; ``heldout``: positions of the episodes the model did not see, None: all)."""
    out = Section()
    task = task_from(dict(meta["task"]), "the model", out.notes)
    recorded = data.midle.get("task", {})
    if task is None or recorded.get("name") != task.name or data.frames["observation.state"].shape[1] != task.n:
        out.notes.append(f"demos {aid} ({recorded.get('name')}) are not of the model's task ({meta['task']['name']}): "
                         "no theta^_t per participant")
        return out
    out.stats, theta_hat, members = participants.analyse(data, aid, model, meta, task, heldout)
    out.notes.append(f"demos {aid}: {out.stats['trust']['verdict']}")
    if out.stats["flagged"]:
        worse = [str(e["episode"]) for e in out.stats["episodes"] if e["worse_than_constant"]]
        out.notes.append(f"demos {aid}: {out.stats['flagged']} episode(s) fit worse under f_phi than under a constant theta "
                         f"({', '.join(worse[:20])}): see the trust checks for what to fix first")
    if draw:
        out.figures.append(("participants", participants.figure(out.stats, theta_hat, data, folder, cfg.dpi, members)))
    return out


def user_study(data: DemosData, aid: str, cfg: Drawing, folder: Path, draw: bool) -> Section:
    """The real-data analysis of demos with conditions, or the note that it is skipped."""
    out = Section()
    out.stats, found = realdata.analyse(data, f"demos {aid}")
    if out.stats["status"] != "analysed":
        out.notes.append(f"user study skipped: {out.stats['reason']}")
    elif out.stats["reason"]:
        out.notes.append(f"user study in demos {aid}: {out.stats['reason']}")
    if found is None or not draw:
        return out
    out.figures.append(("user_study", user_study_figure(found.frames, aid, folder, cfg.dpi)))
    if data.midle.get("task", {}).get("name") == RobotArm.name:
        task = task_from(dict(data.midle["task"]), f"demos {aid}", out.notes)
        panels: dict[str, list[Path2D]] = {}
        for strategy, group in found.frames.groupby("strategy"):
            panels[str(strategy)] = [_demo_path(data, int(e)) for e in sorted(group["episode"].unique())[: cfg.trajectories]]
        what = f"the first {cfg.trajectories} episodes of each robot strategy in demos {aid}"
        out.figures.append(("user_study", trajectory_figure(panels, STRATEGY_COLOURS, task, 1.0 / data.fps, what,
                                                            "user_study_trajectories", folder, cfg.dpi)))
    return out


def _demo_path(data: DemosData, episode: int) -> Path2D:
    i = list(data.episodes["episode_index"]).index(episode)
    start, length = int(data.episodes["dataset_from_index"][i]), int(data.episodes["length"][i])
    x = data.frames["observation.state"][start : start + length].astype(np.float64)
    last = data.frames["observation.next_state"][start + length - 1 : start + length].astype(np.float64)
    goal = data.frames["observation.goal"][start : start + length].astype(np.float64)
    condition = data.episodes["condition"][i]
    return Path2D(f"episode {episode} ({condition})", np.vstack([x, last]), np.vstack([goal, goal[-1:]]))
