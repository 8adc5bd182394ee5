"""Place a cleaned source episode on the fixed grid: segments, gaps and interpolation.

Each signal covers the time between its valid samples; a gap between two valid samples longer
than ``max_gap`` ends a run. An episode's segments are the times every signal covers. With
``on_gap = split`` each segment becomes an episode; with ``reject`` an episode with a gap is
dropped (``gap_rejected``). A segment of duration D gives the grid ``a + k / fps`` for
``k = 0..floor(D * fps)``, so ``floor(D * fps)`` frames (a frame holds x_t and x_{t+1});
segments under ``min_frames`` are dropped (``too_short``). Rows outside every segment are
dropped as ``in_gap`` (inside a gap) or ``outside_span`` (before every signal has started or
after one has ended). Continuous signals are interpolated linearly (``linear``); commands, flags
and goals take the previous sample's value (``previous``, zero-order hold), as a controller
would have seen them; ``mean`` averages the samples of each frame's interval [t_k, t_k+1) (a
fast velocity command read at a lower rate) and ``sum`` adds them (incremental commands, such
as a keyboard's or SpaceMouse's position deltas, whose presses must not fall between frames).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from midle_cli.errors import InvalidInputError
from midle_cli.ingest.clean import Entries, Rules, clean_time, valid_values
from midle_cli.ingest.source import SourceEpisode

MAX_FRAMES = 20_000_000  # one episode's frames; more means a wrong unit or --fps
EPS = 1e-3  # tolerance (in grid steps) for round-off in recorded times (float32 timestamps)


class Segment(NamedTuple):
    """A piece of a source episode on the grid."""

    grid: np.ndarray  # (K+1,) seconds since the source episode's first time
    values: dict[str, np.ndarray]  # signal -> (K+1, k)
    rows: int  # source rows inside the segment


class Outcome(NamedTuple):
    """What became of one source episode."""

    segments: list[Segment]
    dropped: list[Entries]
    altered: list[tuple[int, Entries]]  # (segment number, entries)
    rows_in: int
    rows_dropped: int
    rate: float  # median samples per second of the state's clock (NaN when unknown)


def _runs(t: np.ndarray, max_gap: float) -> list[tuple[float, float]]:
    if len(t) == 0:
        return []
    cuts = np.flatnonzero(np.diff(t) > max_gap)
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [len(t) - 1]])
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends)]


def _intersect(a: list[tuple[float, float]], b: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out = []
    for lo1, hi1 in a:
        for lo2, hi2 in b:
            lo, hi = max(lo1, lo2), min(hi1, hi2)
            if lo <= hi:
                out.append((lo, hi))
    return sorted(out)


def _frames(span: tuple[float, float], fps: float) -> int:
    return int(math.floor((span[1] - span[0]) * fps + EPS))


def normalise(ep: SourceEpisode, rules: Rules) -> Outcome:
    """Apply the cleaning rules to one source episode and resample its segments onto the grid."""
    keeps: dict[int, np.ndarray] = {}
    dropped: list[Entries] = []
    pending: list[Entries] = []
    for ci in range(len(ep.clocks)):
        keeps[ci], entries = clean_time(ep, ci, rules)
        dropped += [e for e in entries if e.action == "dropped"]
        pending += [e for e in entries if e.action != "dropped"]
    valid: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, sig in ep.signals.items():
        idx, vals, entries = valid_values(name, sig, keeps[sig.clock], rules)
        valid[name] = (idx, vals)
        pending += entries
    spans, gap, empty = _spans(ep, valid, rules)
    if rules.on_gap == "reject" and gap:
        spans, reason = [], "gap_rejected"
    else:
        reason = f"no_valid_{empty}" if empty else ""
    kept = [s for s in spans if _frames(s, rules.fps) >= rules.min_frames]
    short = [s for s in spans if _frames(s, rules.fps) < rules.min_frames]
    assign: dict[int, np.ndarray] = {}
    for ci, keep in keeps.items():
        t = ep.clocks[ci].time[keep]
        seg = _assign(t, kept)
        assign[ci] = np.full(len(ep.clocks[ci].time), -1)
        assign[ci][keep] = seg
        out = seg < 0
        why = [reason or _why(v, spans, short) for v in t[out]]
        dropped.append(Entries(ci, keep[out], "", [ep.clocks[ci].column] * int(out.sum()), why, "dropped", [f"{v:.9g}" for v in t[out]]))
    altered = []
    for e in pending:
        seg = assign[e.clock][e.samples]
        for s in np.unique(seg[seg >= 0]):
            m = seg == s
            altered.append((int(s), Entries(e.clock, e.samples[m], e.signal, _pick(e.column, m), _pick(e.reason, m), e.action,
                                            _pick(e.value, m))))
    segments = [_segment(ep, valid, span, rules, int(sum((assign[c] == s).sum() for c in assign))) for s, span in enumerate(kept)]
    rows_in = sum(len(c.time) for c in ep.clocks)
    n_dropped = sum(len(e.samples) for e in dropped)
    return Outcome(segments, dropped, altered, rows_in, n_dropped, _rate(ep, keeps))


def _pick(items: list[str], mask: np.ndarray) -> list[str]:
    return [x for x, m in zip(items, mask) if m]


def _spans(ep: SourceEpisode, valid: dict[str, tuple[np.ndarray, np.ndarray]], rules: Rules) -> tuple[list[tuple[float, float]], bool, str]:
    spans: list[tuple[float, float]] | None = None
    gap, empty = False, ""
    for name, (idx, _) in valid.items():
        t = ep.clocks[ep.signals[name].clock].time[idx]
        runs = _runs(t, rules.max_gap)
        if not runs and not empty:
            empty = name
        gap = gap or len(runs) > 1
        spans = runs if spans is None else _intersect(spans, runs)
    return spans or [], gap, empty


def _assign(t: np.ndarray, spans: list[tuple[float, float]]) -> np.ndarray:
    seg = np.full(len(t), -1)
    for s, (lo, hi) in enumerate(spans):
        seg[(t >= lo) & (t <= hi)] = s
    return seg


def _why(t: float, spans: list[tuple[float, float]], short: list[tuple[float, float]]) -> str:
    if any(lo <= t <= hi for lo, hi in short):
        return "too_short"
    if spans and spans[0][0] < t < spans[-1][1]:
        return "in_gap"
    return "outside_span"


def _segment(ep: SourceEpisode, valid: dict[str, tuple[np.ndarray, np.ndarray]], span: tuple[float, float], rules: Rules,
             rows: int) -> Segment:
    K = _frames(span, rules.fps)
    if K > MAX_FRAMES:
        raise InvalidInputError(
            f"{ep.source}: episode {ep.key}: {span[1] - span[0]:.6g} s at {rules.fps:.6g} frames/s would be {K} frames "
            f"(limit {MAX_FRAMES}); fix: a lower --fps, or check [source] time_unit"
        )
    grid = span[0] + np.arange(K + 1) / rules.fps
    tol = EPS / rules.fps
    values = {}
    for name, (idx, vals) in valid.items():
        t = ep.clocks[ep.signals[name].clock].time[idx]
        method = rules.resample.get(name, "previous")
        if method == "linear":
            values[name] = np.stack([np.interp(grid, t, vals[:, j]) for j in range(vals.shape[1])], axis=1)
            continue
        pos = np.clip(np.searchsorted(t, grid + tol, side="right") - 1, 0, len(t) - 1)
        values[name] = vals[pos]
        if method in ("sum", "mean"):
            values[name] = _window(t, vals, grid - tol, values[name], method)
    return Segment(grid, values, rows)


def _window(t: np.ndarray, vals: np.ndarray, edges: np.ndarray, held: np.ndarray, method: str) -> np.ndarray:
    """Sum or mean of the samples in [t_k, t_k+1) of each grid point (a frame without samples: 0, or the held value)."""
    lo = np.searchsorted(t, edges, side="left")
    hi = np.append(lo[1:], np.searchsorted(t, edges[-1] + (edges[-1] - edges[-2] if len(edges) > 1 else 0.0), side="left"))
    csum = np.concatenate([np.zeros((1, vals.shape[1])), np.cumsum(vals, axis=0)])
    total = csum[hi] - csum[lo]
    count = (hi - lo)[:, None]
    if method == "sum":
        return total
    return np.where(count > 0, total / np.maximum(count, 1), held)


def _rate(ep: SourceEpisode, keeps: dict[int, np.ndarray]) -> float:
    sig = ep.signals.get("state") or next(iter(ep.signals.values()), None)
    if sig is None:
        return float("nan")
    t = ep.clocks[sig.clock].time[keeps[sig.clock]]
    dt = np.diff(t)
    return float(1.0 / np.median(dt)) if len(dt) else float("nan")
