"""What every reader hands to the normaliser: source episodes made of clocks and signals.

A *clock* is one time base of a source (a CSV file's time column, a ROS topic's receive
times); a *signal* is one demos feature (state, command, ...) sampled on one clock, already
converted to the output's units and axis order. Readers also return the untouched source
stream as Arrow tables, written under ``raw/`` in the artifact.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import numpy as np
import pyarrow as pa

from midle_cli.errors import InvalidInputError, MidleError, UsageError
from midle_cli.ingest.mapping import SIGNALS, Mapping, SignalSpec

# per-cell status codes of a signal's values (besides NaN/inf, which are read from the values)
OK, MISSING, NON_NUMERIC = 0, 1, 2
STATUS_REASON = {MISSING: "missing", NON_NUMERIC: "non_numeric"}
R = TypeVar("R")

MAX_ROWS = 10_000_000  # default of ingest.max_rows, the source rows one run reads (docs/commands/ingest.md, "Size")

UNITS: dict[str, float] = {
    "m": 1.0, "cm": 0.01, "mm": 0.001, "um": 1e-6, "in": 0.0254, "ft": 0.3048,
    "rad": 1.0, "deg": math.pi / 180.0, "m/s": 1.0, "cm/s": 0.01, "mm/s": 0.001,
    "rad/s": 1.0, "deg/s": math.pi / 180.0, "1": 1.0,
}


class Clock(NamedTuple):
    """One time base: its times in seconds and the raw-table rows they came from."""

    name: str  # "" for a table's single clock; the topic for message logs
    time: np.ndarray  # (N,) float64 seconds since the episode's first time, NaN where unreadable
    raw_file: str  # the raw/ file holding these rows
    rows: np.ndarray  # (N,) int64 row of each sample in raw_file
    column: str  # what the time was read from (for messages)
    bad: np.ndarray | None = None  # (N,) reason a reader already rejects a row for ("" when fine), or None


class Signal(NamedTuple):
    """One demos feature on one clock, in output units: values (N, k) and a status per cell."""

    clock: int  # index into SourceEpisode.clocks
    values: np.ndarray  # (N, k) float64
    status: np.ndarray  # (N, k) int8: OK, MISSING or NON_NUMERIC
    names: list[str]  # where each entry came from


class SourceEpisode(NamedTuple):
    """An episode as the source recorded it (before any cleaning)."""

    source: str  # the file (or folder) named in messages
    key: str  # the episode's id in the source
    clocks: list[Clock]
    signals: dict[str, Signal]  # by signal name (state, command, assist, executed)
    constants: dict[str, np.ndarray]  # signal name -> (k,) constant value (e.g. a fixed goal)
    participant: str
    condition: str
    extra: dict[str, str]  # more per-episode facts (e.g. the source's task string)


class RawTable(NamedTuple):
    """An untouched source stream, written as ``raw/<name>.parquet`` (a Parquet source file is copied byte for byte)."""

    name: str
    table: pa.Table | Path


class EpisodeStream:
    """Source episodes a reader makes one at a time, reading its files again on each pass, so that no pass holds them all."""

    def __init__(self, count: int, make: Callable[[], Iterator[SourceEpisode]]) -> None:
        self.count, self.make = count, make

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[SourceEpisode]:
        return self.make()


class ReadResult(NamedTuple):
    """A reader's output."""

    episodes: list[SourceEpisode] | EpisodeStream
    raw: list[RawTable]
    rate: float | None  # the rate the source declares (fps, control_freq), if any
    warnings: list[str]
    robot: str | None = None  # the robot the source names (LeRobot's robot_type), if any


class ReadContext(NamedTuple):
    """What a reader needs beside the paths and the mapping."""

    n: int  # the task's state size
    m: int  # the task's command size
    participant: str  # default participant (--participant)
    condition: str  # default condition (--condition)
    assets: str | None  # mesh folder for kinematic replay (--assets)
    max_rows: int = MAX_ROWS  # source rows one run reads (ingest.max_rows)

    def dims(self) -> dict[str, int]:
        """How many entries each signal needs."""
        return dims(self.n, self.m)


class Ref(NamedTuple):
    """A parsed source reference: ``base``, optionally with ``[index]``, ``[a:b]`` or ``[name]``."""

    text: str
    base: str
    select: str | None


_REF = re.compile(r"^(?P<base>.+?)\[(?P<sel>[^\[\]]+)\]$")


def parse_ref(text: str) -> Ref:
    """Split ``base[sel]`` (sel an index, a slice a:b or an entry name)."""
    match = _REF.match(text)
    if match is None:
        return Ref(text, text, None)
    return Ref(text, match["base"], match["sel"].strip())


def select(ref: Ref, width: int, names: list[str] | None, where: str) -> list[int]:
    """Indices of the entries of a width-``width`` field that ``ref`` selects."""
    if ref.select is None:
        return list(range(width))
    sel = ref.select
    if re.fullmatch(r"-?\d+", sel):
        i = int(sel)
        if not -width <= i < width:
            raise InvalidInputError(f"{where}: '{ref.text}' selects entry {i}, but {ref.base} has {width}; fix: use 0..{width - 1}")
        return [i % width]
    if re.fullmatch(r"-?\d*:-?\d*", sel):
        a, b = (int(v) if v else None for v in sel.split(":"))
        picked = list(range(width))[slice(a, b)]
        if not picked:
            raise InvalidInputError(f"{where}: '{ref.text}' selects no entry of {ref.base} (width {width})")
        return picked
    if names and sel in names:
        return [names.index(sel)]
    known = ", ".join(names[:30]) if names else "none (the source gives no names; use an index)"
    raise InvalidInputError(f"{where}: '{ref.text}': {ref.base} has no entry named '{sel}'; its names: {known}")


def shape_signal(name: str, values: np.ndarray, status: np.ndarray, spec: SignalSpec, dim: int, labels: list[str],
                 where: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Apply the mapping's order, unit, scale and offset to (N, k) source values; check the width."""
    if spec.order is not None:
        bad = [i for i in spec.order if not 0 <= i < values.shape[1]]
        if bad:
            raise UsageError(f"{where}: [order] {name} = {list(spec.order)} names entries {bad}, but the source gives {values.shape[1]}")
        idx = list(spec.order)
        values, status, labels = values[:, idx], status[:, idx], [labels[i] for i in idx]
    if values.shape[1] != dim:
        raise UsageError(
            f"{where}: {name} has {values.shape[1]} entries ({', '.join(labels[:12])}), the task needs {dim}; "
            f"fix: list {dim} entries in [signals] {name} (or pick them with [order] {name})"
        )
    factor = UNITS[spec.unit] if spec.unit else 1.0
    scale = _broadcast(spec.scale, dim, f"[scale] {name}", where)
    offset = _broadcast(spec.offset, dim, f"[offset] {name}", where)
    with np.errstate(over="ignore", invalid="ignore"):
        out = values.astype(np.float64) * factor * scale + offset
    return out, status, labels


def joined(name: str, parts: list[tuple[np.ndarray, np.ndarray, list[str]]], mapping: Mapping, ctx: ReadContext
           ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A signal read from several references: their (N, k) values, statuses and labels side by side, in output units."""
    values, status = np.concatenate([p[0] for p in parts], 1), np.concatenate([p[1] for p in parts], 1)
    labels = [label for p in parts for label in p[2]]
    return shape_signal(name, values, status, mapping.spec(name), ctx.dims()[name], labels, mapping.where)


def _broadcast(values: tuple[float, ...], dim: int, label: str, where: str) -> np.ndarray:
    if len(values) == 1:
        return np.full(dim, values[0])
    if len(values) != dim:
        raise UsageError(f"{where}: {label} has {len(values)} values; give 1 or {dim}")
    return np.asarray(values, dtype=np.float64)


def limits_of(spec: SignalSpec, dim: int, name: str, where: str) -> np.ndarray | None:
    """(dim, 2) lower/upper limits of a signal, or None when it has none."""
    if spec.limits is None:
        return None
    if len(spec.limits) == 1:
        return np.repeat(np.asarray(spec.limits, dtype=np.float64), dim, axis=0)
    if len(spec.limits) != dim:
        raise UsageError(f"{where}: [limits] {name} has {len(spec.limits)} pairs; give 1 or {dim}")
    return np.asarray(spec.limits, dtype=np.float64)


def check_rows(rows: int, where: str, what: str, limit: int, counted: str = "") -> None:
    """Refuse more source rows than one run reads (``ingest.max_rows``), naming the files, the count, the limit and the fix."""
    if rows > limit:
        count = f"at least {rows}" if counted else str(rows)
        raise InvalidInputError(
            f"{where}: {count} {what}{counted}, more than ingest.max_rows = {limit}, the source rows one run reads; "
            f"fix: ingest the logs in parts of at most {limit} rows, or --set ingest.max_rows=N on a machine with the memory"
        )


def read_each(paths: list[Path], ctx: ReadContext, count: Callable[[Path], int],
              read_one: Callable[[Path, int, int], tuple[SourceEpisode, RawTable]], what: str, noun: str) -> ReadResult:
    """Read logs of messages, one episode each by ``read_one(path, k, messages of the earlier logs)``.

    Refused before reading when ``count`` finds more than ``ctx.max_rows`` messages; a damaged log (a ``what``, such as
    ROS bag) is an InvalidInputError naming it.
    """
    counts = [_guarded(path, what, noun, functools.partial(count, path)) for path in paths]
    check_rows(sum(counts), ", ".join(str(p) for p in paths), "messages", ctx.max_rows)
    episodes: list[SourceEpisode] = []
    raw: list[RawTable] = []
    used = 0  # messages the earlier files held
    for k, path in enumerate(paths):
        ep, table = _guarded(path, what, noun, functools.partial(read_one, path, k, used))
        episodes.append(ep)
        raw.append(table)
        used += table.table.num_rows if isinstance(table.table, pa.Table) else 0
    return ReadResult(episodes, raw, None, [])


def _guarded(path: Path, what: str, noun: str, read: Callable[[], R]) -> R:
    """``read()``, with a damaged file's many exception types turned into one InvalidInputError naming it."""
    try:
        return read()
    except MidleError:
        raise
    except Exception as exc:  # noqa: BLE001 - the mcap and rosbags readers signal damage with many exception types
        reason = f"not a readable {what} ({type(exc).__name__}: {exc}); the {noun} is truncated or damaged"
        raise InvalidInputError(f"{path}: {reason}") from None


def parse_numbers(cells: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Numbers from raw cells (strings, numbers, None): (values float64, status int8)."""
    values = np.full(len(cells), np.nan)
    status = np.zeros(len(cells), dtype=np.int8)
    for i, cell in enumerate(cells):
        if cell is None or (isinstance(cell, str) and not cell.strip()):
            status[i] = MISSING
            continue
        try:
            values[i] = float(cell)
        except (TypeError, ValueError, OverflowError):
            status[i] = NON_NUMERIC
    return values, status


def dims(task_n: int, task_m: int) -> dict[str, int]:
    """How many entries each signal needs for a task."""
    return {"state": task_n, "goal": task_n, "command": task_m, "assist": task_m, "executed": task_m, "segment": 1}


def constants(mapping: Mapping, task_n: int, task_m: int) -> dict[str, np.ndarray]:
    """Signals the mapping gives as constant numbers, checked against the task's sizes."""
    need = dims(task_n, task_m)
    out = {}
    for name in SIGNALS:
        spec = mapping.signals.get(name)
        if spec is None or spec.constant is None:
            continue
        value, _, _ = shape_signal(name, np.asarray([spec.constant]), np.zeros((1, len(spec.constant)), dtype=np.int8), spec,
                                   need[name], [str(v) for v in spec.constant], mapping.where)
        out[name] = value[0]
    return out


def episode_selection(spec: str | None) -> list[tuple[int, int | None]] | None:
    """Source episode positions ``spec`` keeps ("0:20", "3", "0:10,40:50", "40:"), as [start, stop) ranges; None keeps all."""
    if spec is None:
        return None
    ranges: list[tuple[int, int | None]] = []
    for part in spec.split(","):
        match = re.fullmatch(r"\s*(\d*)\s*(:?)\s*(\d*)\s*", part)
        if match is None or not (match[1] or match[2]):
            raise UsageError(f"--episodes {spec!r}: '{part}' is not a position or a range of positions; fix: e.g. --episodes 0:20 "
                             "(the first 20 source episodes) or 0,3,7")
        start = int(match[1] or 0)
        stop = None if match[2] and not match[3] else int(match[3]) if match[2] else start + 1
        if stop is not None and stop <= start:
            raise UsageError(f"--episodes {spec!r}: '{part}' selects no episode (the end must be after the start); fix: e.g. 0:20")
        ranges.append((start, stop))
    return ranges


def selected(ranges: list[tuple[int, int | None]] | None, position: int) -> bool:
    """Whether the source episode at ``position`` is kept."""
    return ranges is None or any(a <= position and (b is None or position < b) for a, b in ranges)
