"""Normalised segments -> the demos columns, the quarantine table and the run's summary.

Signals the source lacks are derived and listed in the summary: without ``assist`` the robot
did not intervene (uR = uH), or uR = (u - (1 - alpha) uH) / alpha when ``executed`` is given;
without ``executed``, u = alpha uR + (1 - alpha) uH (= uH without a robot); without ``goal``
the goal is zero (a warning). The mapping may read the command as an absolute position target
(``command_type = "target"``: the demos hold target - x_t, and so do assist and executed where
given) and take the goal from the states: ``goal = "final"`` (each episode's last state, where
a reach ends) or ``"segment_end"`` (the state where each phase of the ``segment`` signal ends: runs of
equal whole numbers of a phase column, or the sides of a continuous signal's range, such as a hand that
closes on an object and opens again: reach, carry, return).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from midle_cli.ingest.clean import QuarantineLog, Rules
from midle_cli.ingest.resample import Outcome, Segment
from midle_cli.ingest.source import SourceEpisode
from midle_cli.tasks import Task

FRAME_SIGNALS = {"command": "action", "assist": "assist.action", "executed": "action.executed", "goal": "observation.goal"}
EXTRA_COLUMNS = ("source_file", "source_episode", "segment", "source_start_s")


def _derive(seg: Segment, fixed: dict[str, np.ndarray], alpha: float, K: int, n: int, derived: set[str],
            reading: Reading | None = None) -> dict[str, np.ndarray]:
    reading = reading or Reading()
    v = {k: a[:K] for k, a in seg.values.items()}
    for name, value in fixed.items():
        v[name] = np.tile(value, (K, 1))
    if reading.command_type == "target":  # an absolute position target: the demos hold the gap the robot's controller closes
        for name in ("command", "assist", "executed"):
            if name in v:
                v[name] = v[name] - seg.values["state"][:K]
    if reading.goal_from == "final":
        v["goal"] = np.tile(seg.values["state"][K], (K, 1))
        derived.add("observation.goal (final state)")
    elif reading.goal_from == "segment_end":
        v["goal"] = _segment_ends(seg.values["state"], seg.values["segment"][:, 0], K, reading.threshold)
        derived.add("observation.goal (state at each segment's end)")
    if reading.command_type == "target":
        derived.add("action (target - state)")
    v.pop("segment", None)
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


class Reading(NamedTuple):
    """How the mapping reads the command and the goal (``Mapping.command_type``, goal ``derive``)."""

    command_type: str = "velocity"
    goal_from: str | None = None
    threshold: float | None = None  # the level of the segment signal where a phase ends ([threshold] segment)


HYSTERESIS = (0.4, 0.6)  # a continuous segment signal switches phase above 60 % of its range in the episode, back below 40 %


def phases(signal: np.ndarray, threshold: float | None = None) -> np.ndarray:
    """(K,) a phase label per frame: which side of ``threshold`` the signal is on; without one, the signal itself where it holds
    whole numbers (a phase column), else which side of its range's middle, with hysteresis (a hand or gripper joint: open,
    closed, open again)."""
    if threshold is not None:
        return (signal > threshold).astype(np.float64)
    if np.array_equal(signal, np.round(signal)):
        return signal
    low, high = float(signal.min()), float(signal.max())
    if high - low <= 0:
        return np.zeros_like(signal)
    share = (signal - low) / (high - low)
    out = np.zeros(len(signal))
    side = float(share[0] > 0.5)
    for k, v in enumerate(share):
        side = 1.0 if v > HYSTERESIS[1] else 0.0 if v < HYSTERESIS[0] else side
        out[k] = side
    return out


def _segment_ends(state: np.ndarray, signal: np.ndarray, K: int, threshold: float | None = None) -> np.ndarray:
    """(K, n) each frame's goal: the state where its phase (``phases`` of the segment signal) ends, the state after its last frame."""
    label = phases(signal[:K], threshold)
    change = np.flatnonzero(label[1:K] != label[: K - 1])  # frame j ends a run where frame j + 1 has another label
    ends = np.append(change, K - 1)
    last = ends[np.searchsorted(ends, np.arange(K))]  # (K,) the last frame of each frame's run
    return state[last + 1]


class Assembler:
    """Turns normalised source episodes, one at a time, into demos frames; keeps the episodes table, quarantine and counts."""

    def __init__(self, task: Task, alpha: float, reading: Reading | None = None) -> None:
        self.task, self.alpha, self.reading = task, alpha, reading or Reading()
        self.rows: list[dict[str, Any]] = []  # one per output episode: participant, condition, EXTRA_COLUMNS, the source's extras
        self.lengths: list[int] = []
        self.log = QuarantineLog()
        self.derived: set[str] = set()
        self.outcomes: list[tuple[int, int, float]] = []  # (rows_in, rows_dropped, rate) per source episode
        self.extra_keys: set[str] = set()  # every source episode's extras, kept or not, is a column

    def add(self, ep: SourceEpisode, out: Outcome) -> list[dict[str, np.ndarray]]:
        """The frames of each kept segment of one source episode (vector columns, (K, k) each); logs its quarantine."""
        for e in out.dropped:
            self.log.add(ep, e, -1)
        first = len(self.lengths)
        for s, entries in out.altered:
            self.log.add(ep, entries, first + s)
        self.outcomes.append((out.rows_in, out.rows_dropped, out.rate))
        self.extra_keys.update(ep.extra)
        blocks = []
        for s, seg in enumerate(out.segments):
            K = len(seg.grid) - 1
            v = _derive(seg, ep.constants, self.alpha, K, self.task.n, self.derived, self.reading)
            block = {"observation.state": seg.values["state"][:K], "observation.next_state": seg.values["state"][1 : K + 1]}
            block.update({feature: v[name] for name, feature in FRAME_SIGNALS.items()})
            blocks.append(block)
            self.lengths.append(K)
            self.rows.append({"participant": ep.participant, "condition": ep.condition, "source_file": ep.source,
                              "source_episode": ep.key, "segment": s, "source_start_s": float(seg.grid[0]),
                              **{f"extra:{k}": v for k, v in ep.extra.items()}})
        return blocks

    def episodes(self) -> dict[str, list[Any]]:
        """The episodes table (without the stats columns the writer adds)."""
        extra = {k: [row[k] for row in self.rows] for k in ("participant", "condition", *EXTRA_COLUMNS)}
        extra.update({k: [row.get(f"extra:{k}", "") for row in self.rows] for k in sorted(self.extra_keys)})
        return _episodes(extra, self.lengths, self.task)

    def summary(self, rules: Rules) -> dict[str, Any]:
        """What the run read, used and dropped (the manifest's summary)."""
        rows_in = sum(o[0] for o in self.outcomes)
        rows_dropped = sum(o[1] for o in self.outcomes)
        rates = [o[2] for o in self.outcomes if np.isfinite(o[2])]
        return {
            "source_episodes": len(self.outcomes),
            "duration_s": round(float(sum(self.lengths)) / rules.fps, 6),
            "rows_in": rows_in,
            "rows_used": rows_in - rows_dropped,
            "rows_dropped": rows_dropped,
            "rate_before_hz": round(float(np.median(rates)), 6) if rates else None,
            "rate_after_hz": rules.fps,
            "quarantine": self.log.counts(),
            "derived": sorted(self.derived),
        }


def _episodes(extra: dict[str, list[Any]], lengths: list[int], task: Task) -> dict[str, list[Any]]:
    E = len(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist() if lengths else []
    texts = extra.get("source_task") or [""] * E  # the source's own task text, where it has one, is what LeRobot shows per frame
    return {
        "episode_index": list(range(E)), "tasks": [[text or task.name] for text in texts], "length": list(lengths),
        "data/chunk_index": [0] * E, "data/file_index": [0] * E,
        "dataset_from_index": starts, "dataset_to_index": [a + k for a, k in zip(starts, lengths)],
        "meta/episodes/chunk_index": [0] * E, "meta/episodes/file_index": [0] * E,
        "task": [task.name] * E, "learner": [""] * E, "participant": extra.pop("participant"), "condition": extra.pop("condition"),
        "seed": [-1] * E, "theta_star": [list(task.theta_star)] * E, **extra,
    }
