"""The cleaning rules, each counted in the quarantine table with its reason.

Rules, in the order they apply (docs/formats.md, "Normalisation and the quarantine"):

- ``wrong_field_count`` / ``invalid_json`` / ``blank_line``: a row the reader cannot split into
  fields is dropped.
- ``time_missing``: a row whose time cannot be read is dropped.
- ``time_backwards`` / ``reordered``: with ``time_order = drop`` a row earlier than a row before
  it is dropped; with ``sort`` the rows are sorted by time and each moved row is counted.
- ``time_duplicate``: a row with the same time as the row kept before it is dropped (the first
  one is kept).
- all times equal, or (``drop``) every time after the first earlier than it: the episode cannot
  be placed on a grid, an error (exit 3).
- ``missing`` / ``non_numeric`` / ``nan`` / ``inf`` / ``out_of_range``: a value that is absent,
  not a number, not finite or outside the mapping's ``[limits]`` (with ``out_of_range = drop``)
  is removed from its signal; the grid takes that signal from its valid neighbours (``filled``).
- ``clipped``: with ``out_of_range = clip`` a value outside its limits is set to the limit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pyarrow as pa

from midle_cli.errors import InvalidInputError
from midle_cli.ingest.source import STATUS_REASON, Clock, Signal, SourceEpisode

COLUMNS = ("episode_index", "source_file", "source_episode", "raw_file", "raw_row", "time", "signal", "column", "reason",
           "action", "value")


class Rules(NamedTuple):
    """The normalisation settings of one run."""

    fps: float
    max_gap: float
    on_gap: str  # split | reject
    time_order: str  # drop | sort
    out_of_range: str  # drop | clip
    min_frames: int
    limits: dict[str, np.ndarray | None]  # signal -> (k, 2) or None
    resample: dict[str, str]  # signal -> linear | previous


class Entries(NamedTuple):
    """Quarantine entries of one clock: sample indices (into the clock) with reason and action."""

    clock: int
    samples: np.ndarray  # (E,) int64 sample indices
    signal: str
    column: list[str]
    reason: list[str]
    action: str  # dropped | filled | clipped | reordered
    value: list[str]


class QuarantineLog:
    """Every dropped or altered row, collected over a run and written as meta/quarantine.parquet."""

    def __init__(self) -> None:
        self.columns: dict[str, list] = {c: [] for c in COLUMNS}

    def add(self, ep: SourceEpisode, entries: Entries, episode_index: int) -> None:
        """Record entries of one episode (episode_index -1 for rows that were dropped)."""
        clock = ep.clocks[entries.clock]
        n = len(entries.samples)
        if n == 0:
            return
        c = self.columns
        c["episode_index"] += [episode_index] * n
        c["source_file"] += [ep.source] * n
        c["source_episode"] += [ep.key] * n
        c["raw_file"] += [clock.raw_file] * n
        c["raw_row"] += clock.rows[entries.samples].tolist()
        c["time"] += clock.time[entries.samples].tolist()
        c["signal"] += [entries.signal] * n
        c["column"] += entries.column
        c["reason"] += entries.reason
        c["action"] += [entries.action] * n
        c["value"] += entries.value

    def counts(self) -> dict[str, int]:
        """Entries per reason."""
        reasons, counts = np.unique(np.asarray(self.columns["reason"], dtype=object).astype(str), return_counts=True)
        return {str(r): int(k) for r, k in zip(reasons, counts)}

    def table(self) -> pa.Table:
        """The quarantine as an Arrow table (schema: schemas/demos.schema.json, quarantine_columns)."""
        c = self.columns
        types = {"episode_index": pa.int64(), "raw_row": pa.int64(), "time": pa.float64()}
        return pa.table({k: pa.array(c[k], type=types.get(k, pa.string())) for k in COLUMNS})


def _entries(clock: int, index: np.ndarray, reason: str, action: str, column: str, value: list[str], signal: str = "") -> Entries:
    n = len(index)
    return Entries(clock, np.asarray(index, dtype=np.int64), signal, [column] * n, [reason] * n, action, value)


def clean_time(ep: SourceEpisode, ci: int, rules: Rules) -> tuple[np.ndarray, list[Entries]]:
    """Sample indices of a clock kept in time order, and the entries of the rows dropped or moved."""
    clock = ep.clocks[ci]
    t = clock.time
    raw = [f"{v:.9g}" for v in t]
    out: list[Entries] = []
    rejected = np.zeros(len(t), dtype=bool) if clock.bad is None else clock.bad != ""
    if rejected.any():
        rows = np.flatnonzero(rejected)
        out.append(Entries(ci, rows, "", [""] * len(rows), [str(r) for r in clock.bad[rows]], "dropped", [""] * len(rows)))  # type: ignore[index]
    finite = np.isfinite(t) & ~rejected
    missing = np.flatnonzero(~np.isfinite(t) & ~rejected)
    out.append(_entries(ci, missing, "time_missing", "dropped", clock.column, [""] * len(missing)))
    idx = np.flatnonzero(finite)
    if rules.time_order == "sort":
        order = np.argsort(t[idx], kind="stable")
        moved = idx[order != np.arange(len(idx))]
        out.append(_entries(ci, moved, "reordered", "reordered", clock.column, [raw[i] for i in moved]))
        idx = idx[order]
        dup = np.zeros(len(idx), dtype=bool)
        dup[1:] = t[idx][1:] == t[idx][:-1]
        back = np.zeros(len(idx), dtype=bool)
    else:
        tv = t[idx]
        prev_max = np.concatenate([[-np.inf], np.maximum.accumulate(tv)[:-1]]) if len(tv) else tv
        back, dup = tv < prev_max, tv == prev_max
    out.append(_entries(ci, idx[back], "time_backwards", "dropped", clock.column, [raw[i] for i in idx[back]]))
    out.append(_entries(ci, idx[dup], "time_duplicate", "dropped", clock.column, [raw[i] for i in idx[dup]]))
    keep = idx[~(back | dup)]
    if len(keep) == 1 and len(idx) > 1 and (t[idx] != t[keep[0]]).any():
        raise InvalidInputError(
            f"{ep.source}: episode {ep.key}: {int(back.sum())} of the {len(idx)} timestamps of {clock.column or 'the time column'} "
            f"are earlier than the first one (row {clock.rows[keep[0]]}), so every row after it is dropped as time_backwards "
            f"({_clock_label(clock)}); fix: --set ingest.time_order=sort to sort the rows by time, or map the right [source] time"
        )
    if len(keep) == 1 and len(idx) > 1:
        raise InvalidInputError(
            f"{ep.source}: episode {ep.key}: all {len(idx)} timestamps of {clock.column or 'the time column'} are equal "
            f"({_clock_label(clock)}); fix: map a time column that advances ([source] time) or give [source] rate"
        )
    return keep, out


def _clock_label(clock: Clock) -> str:
    return f"{clock.name + ': ' if clock.name else ''}rows {clock.rows[0]}..{clock.rows[-1]} of {clock.raw_file}"


def valid_values(name: str, sig: Signal, keep: np.ndarray, rules: Rules) -> tuple[np.ndarray, np.ndarray, list[Entries]]:
    """The kept samples of a signal whose values are usable: (indices, values (V, k)) and the entries of the others."""
    values = sig.values[keep].copy()
    status = sig.status[keep]
    bad_reason = np.full(values.shape, "", dtype=object)
    for code, reason in STATUS_REASON.items():
        bad_reason[status == code] = reason
    ok = status == 0
    bad_reason[ok & np.isnan(values)] = "nan"
    bad_reason[ok & np.isinf(values)] = "inf"
    entries: list[Entries] = []
    limits = rules.limits.get(name)
    if limits is not None:
        finite = bad_reason == ""
        low, high = limits[:, 0], limits[:, 1]
        outside = finite & ((values < low) | (values > high))
        if rules.out_of_range == "clip":
            rows = np.flatnonzero(outside.any(1))
            cols = [sig.names[int(np.flatnonzero(outside[r])[0])] for r in rows]
            vals = [f"{values[r, np.flatnonzero(outside[r])[0]]:.9g}" for r in rows]
            entries.append(Entries(sig.clock, keep[rows], name, cols, ["clipped"] * len(rows), "clipped", vals))
            values = np.clip(values, low, high)
        else:
            bad_reason[outside] = "out_of_range"
    bad = bad_reason != ""
    rows = np.flatnonzero(bad.any(1))
    first = [int(np.flatnonzero(bad[r])[0]) for r in rows]
    entries.append(Entries(sig.clock, keep[rows], name, [sig.names[j] for j in first],
                           [str(bad_reason[r, j]) for r, j in zip(rows, first)], "filled",
                           [_cell(sig, int(keep[r]), j) for r, j in zip(rows, first)]))
    good = ~bad.any(1)
    return keep[good], values[good], entries


def _cell(sig: Signal, i: int, j: int) -> str:
    return "" if sig.status[i, j] else f"{sig.values[i, j]:.9g}"
