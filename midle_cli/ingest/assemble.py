"""Normalised segments -> the demos columns, the quarantine table and the run's summary.

Signals the source lacks are derived and listed in the summary: without ``assist`` the robot
did not intervene (uR = uH), or uR = (u - (1 - alpha) uH) / alpha when ``executed`` is given;
without ``executed``, u = alpha uR + (1 - alpha) uH (= uH without a robot); without ``goal``
the goal is zero (a warning).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from midle_cli.artifacts.demos import DemosData
from midle_cli.ingest.clean import QuarantineLog, Rules
from midle_cli.ingest.resample import Outcome, Segment
from midle_cli.ingest.source import SourceEpisode
from midle_cli.tasks import Task

FRAME_SIGNALS = {"command": "action", "assist": "assist.action", "executed": "action.executed", "goal": "observation.goal"}
EXTRA_COLUMNS = ("source_file", "source_episode", "segment", "source_start_s")


class Assembled(NamedTuple):
    """The demos content of a run and what happened on the way."""

    data: DemosData
    quarantine: QuarantineLog
    summary: dict[str, Any]


def _derive(seg: Segment, fixed: dict[str, np.ndarray], alpha: float, K: int, n: int, derived: set[str]) -> dict[str, np.ndarray]:
    v = {k: a[:K] for k, a in seg.values.items()}
    for name, value in fixed.items():
        v[name] = np.tile(value, (K, 1))
    u_h = v["command"]
    if "assist" not in v:
        if "executed" in v and alpha > 0:
            v["assist"] = (v["executed"] - (1 - alpha) * u_h) / alpha
        else:
            v["assist"] = u_h.copy()
        derived.add("assist.action")
    if "executed" not in v:
        v["executed"] = alpha * v["assist"] + (1 - alpha) * u_h
        derived.add("action.executed")
    if "goal" not in v:
        v["goal"] = np.zeros((K, n))
        derived.add("observation.goal")
    return v


def assemble(results: list[tuple[SourceEpisode, Outcome]], task: Task, rules: Rules, alpha: float) -> Assembled:
    """Concatenate every kept segment into demos frames and episodes; log the quarantine."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("observation.state", "observation.next_state", *FRAME_SIGNALS.values())}
    episodes: dict[str, list[Any]] = {k: [] for k in ("participant", "condition", *EXTRA_COLUMNS)}
    extra_keys = sorted({k for ep, _ in results for k in ep.extra})
    for k in extra_keys:
        episodes[k] = []
    lengths: list[int] = []
    log = QuarantineLog()
    derived: set[str] = set()
    for ep, out in results:
        for e in out.dropped:
            log.add(ep, e, -1)
        first = len(lengths)
        for s, entries in out.altered:
            log.add(ep, entries, first + s)
        for s, seg in enumerate(out.segments):
            K = len(seg.grid) - 1
            v = _derive(seg, ep.constants, alpha, K, task.n, derived)
            cols["observation.state"].append(seg.values["state"][:K])
            cols["observation.next_state"].append(seg.values["state"][1 : K + 1])
            for name, feature in FRAME_SIGNALS.items():
                cols[feature].append(v[name])
            lengths.append(K)
            for key, value in (("participant", ep.participant), ("condition", ep.condition), ("source_file", ep.source),
                               ("source_episode", ep.key), ("segment", s), ("source_start_s", float(seg.grid[0]))):
                episodes[key].append(value)
            for k in extra_keys:
                episodes[k].append(ep.extra.get(k, ""))
    data = _data(cols, episodes, lengths, task, rules.fps)
    return Assembled(data, log, _summary(results, lengths, log, derived, rules))


def _data(cols: dict[str, list[np.ndarray]], extra: dict[str, list[Any]], lengths: list[int], task: Task, fps: float) -> DemosData:
    E, N = len(lengths), int(sum(lengths))
    frame_index = np.concatenate([np.arange(k) for k in lengths]) if lengths else np.zeros(0, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist() if lengths else []
    frames: dict[str, np.ndarray] = {
        "index": np.arange(N), "episode_index": np.repeat(np.arange(E), lengths), "frame_index": frame_index,
        "timestamp": frame_index / fps, "task_index": np.zeros(N, dtype=np.int64),
        "next.done": np.concatenate([np.arange(k) == k - 1 for k in lengths]) if lengths else np.zeros(0, dtype=bool),
    }
    for feature, parts in cols.items():
        width = task.n if feature.startswith("observation") else task.m
        frames[feature] = np.concatenate(parts) if parts else np.zeros((0, width))
    texts = extra.get("source_task") or [""] * E  # the source's own task text, where it has one, is what LeRobot shows per frame
    episodes: dict[str, list[Any]] = {
        "episode_index": list(range(E)), "tasks": [[text or task.name] for text in texts], "length": list(lengths),
        "data/chunk_index": [0] * E, "data/file_index": [0] * E,
        "dataset_from_index": starts, "dataset_to_index": [a + k for a, k in zip(starts, lengths)],
        "meta/episodes/chunk_index": [0] * E, "meta/episodes/file_index": [0] * E,
        "task": [task.name] * E, "learner": [""] * E, "participant": extra.pop("participant"), "condition": extra.pop("condition"),
        "seed": [-1] * E, "theta_star": [list(task.theta_star)] * E, **extra,
    }
    return DemosData(frames, episodes, {}, fps, {})


def _summary(results: list[tuple[SourceEpisode, Outcome]], lengths: list[int], log: QuarantineLog, derived: set[str],
             rules: Rules) -> dict[str, Any]:
    rows_in = sum(o.rows_in for _, o in results)
    rows_dropped = sum(o.rows_dropped for _, o in results)
    rates = [o.rate for _, o in results if np.isfinite(o.rate)]
    return {
        "source_episodes": len(results),
        "duration_s": round(float(sum(lengths)) / rules.fps, 6),
        "rows_in": rows_in,
        "rows_used": rows_in - rows_dropped,
        "rows_dropped": rows_dropped,
        "rate_before_hz": round(float(np.median(rates)), 6) if rates else None,
        "rate_after_hz": rules.fps,
        "quarantine": log.counts(),
        "derived": sorted(derived),
    }
