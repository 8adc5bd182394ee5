"""LeRobot datasets, codebase versions v2.0, v2.1 and v3.0 (this project's demos are v3.0 too).

The version decides where the metadata lives: v2.x keep ``meta/episodes.jsonl`` and
``meta/tasks.jsonl`` (v2.0 with ``meta/stats.json``, v2.1 with ``meta/episodes_stats.jsonl``)
and one data file per episode; v3.0 keeps ``meta/episodes/*/*.parquet`` and
``meta/tasks.parquet`` and several episodes per data file. Every version has
``meta/info.json`` with ``fps`` and ``features``, whose ``names`` may be a flat list, a nested
list, a dict of lists or null; a ``names`` length that differs from ``shape[0]`` is reported.
Without a mapping: time ``timestamp``, episode ``episode_index``, state ``observation.state``,
command ``action``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import contain, timebase
from midle_cli.ingest.mapping import SIGNALS, Mapping
from midle_cli.ingest.source import (
    Clock,
    EpisodeStream,
    RawTable,
    ReadContext,
    ReadResult,
    Signal,
    SourceEpisode,
    check_rows,
    constants,
    joined,
    parse_ref,
    select,
)

VERSIONS = ("v2.0", "v2.1", "v3.0")
BATCH_ROWS = 65_536  # rows converted at a time: the file's other columns and Arrow's copies never sit in memory whole
READ_BUFFER = 1 << 20  # bytes of a column chunk read at a time, so that a large row group is not read whole
META_FILES = {"v2.0": ("meta/episodes.jsonl", "meta/tasks.jsonl"), "v2.1": ("meta/episodes.jsonl", "meta/tasks.jsonl"),
              "v3.0": ("meta/tasks.parquet",)}


def flat_names(key: str, feature: dict[str, Any]) -> tuple[list[str] | None, str | None]:
    """A feature's entry names as one flat list (or None), and a problem when they do not fit its shape."""
    names = feature.get("names")
    if names is None:
        return None, None
    flat: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for value in node.values():
                walk(value)
        elif isinstance(node, (list, tuple)):
            for value in node:
                walk(value)
        else:
            flat.append(str(node))

    walk(names)
    shape = feature.get("shape") or [1]
    if len(flat) != int(np.prod(shape)):
        return flat, f"features.{key}.names has {len(flat)} entries but shape is {list(shape)}"
    return flat, None


def _info(folder: Path) -> dict[str, Any]:
    path = folder / "meta" / "info.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InvalidInputError(f"{folder}: not a LeRobot dataset (no meta/info.json); fix: give the dataset's root folder") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{path}: cannot be read as JSON ({exc}); the dataset is damaged") from None
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version not in VERSIONS:
        raise InvalidInputError(
            f"{path}: codebase_version {version!r} is not supported (known: {', '.join(VERSIONS)}); "
            "fix: convert the dataset with LeRobot's conversion script to v2.1 or v3.0"
        )
    fps = info.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0):
        raise InvalidInputError(f"{path}: fps must be a positive number of frames per second, got {fps!r}; "
                                "fix: correct fps in meta/info.json (or remove it to use the timestamps' rate)")
    missing = [m for m in META_FILES[version] if not (folder / m).is_file()]
    if missing or not isinstance(info.get("features"), dict):
        what = ", ".join(missing) or "meta/info.json features"
        raise InvalidInputError(f"{folder}: a LeRobot {version} dataset needs {what}; the dataset is incomplete")
    return info


def _tasks(folder: Path, version: str) -> dict[int, str]:
    """Task strings by task_index, from meta/tasks.parquet (v3.0) or meta/tasks.jsonl (v2.x)."""
    if version == "v3.0":
        path = folder / "meta" / "tasks.parquet"
        try:
            table = pq.read_table(path).to_pydict()
        except (OSError, pa.ArrowException) as exc:
            raise InvalidInputError(f"{path}: not a readable Parquet file ({exc}); the dataset is truncated or damaged") from None
        key = "task" if "task" in table else next((k for k in table if k != "task_index"), None)
        tasks = table.get(key, []) if key else []
        return dict(zip(table.get("task_index", range(len(tasks))), (str(t) for t in tasks)))
    path = folder / "meta" / "tasks.jsonl"
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{path}: cannot be read ({exc}); the dataset is damaged") from None
    out = {}
    for number, line in enumerate(lines, 1):
        if line.strip():
            try:
                row = json.loads(line)
                out[int(row["task_index"])] = str(row["task"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise InvalidInputError(
                    f"{path}: line {number} is not a task ({type(exc).__name__}: {exc}); expected "
                    '{"task_index": <int>, "task": "<text>"}; fix: repair the line'
                ) from None
    return out


def _raw(folder: Path, k: int) -> list[RawTable]:
    """Every Parquet file copied as is, and the text of every other file, so nothing of the dataset is lost."""
    out: list[RawTable] = []
    paths, texts = [], []
    for path in contain.folder_files(folder):
        rel = path.relative_to(folder).as_posix()
        if path.suffix == ".parquet":
            out.append(RawTable(f"{k:03d}-{rel.removesuffix('.parquet')}", path))
        else:
            paths.append(rel)
            texts.append(_text(path) if path.suffix in (".json", ".jsonl", ".md", ".txt") else None)
    out.append(RawTable(f"{k:03d}-files", pa.table({"path": pa.array(paths, pa.string()), "text": pa.array(texts, pa.string())})))
    return out


def _text(path: Path) -> str | None:
    """A metadata file's text for raw/, or None when it is not UTF-8 (like any other non-text file)."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot be read ({exc.strerror or exc}); fix: make it readable") from None


def read(paths: list[Path], fmt: str, mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """Read LeRobot dataset folders into source episodes, made one at a time (refused before reading past ``ctx.max_rows`` rows)."""
    raw: list[RawTable] = []
    rates, warnings, plans = [], [], []
    datasets = [(folder, _info(folder), _data_files(folder)) for folder in paths]
    check_rows(sum(_rows(file) for _, _, files in datasets for file in files), ", ".join(str(p) for p in paths), "rows in data/",
               ctx.max_rows)
    for k, (folder, info, files) in enumerate(datasets):
        m = mapping.with_defaults(time="timestamp", episode="episode_index", state="observation.state", command="action")
        names, problems = {}, {}
        for key, feature in info["features"].items():
            if isinstance(feature, dict) and feature.get("dtype") not in ("video", "image"):
                names[key], problem = flat_names(key, feature)
                if problem:
                    problems[key] = problem
        warnings += [f"{folder}: {p}" for p in problems.values()]
        tasks = _tasks(folder, info["codebase_version"])
        tables = _raw(folder, k)
        raw += tables
        by_path = {t.table: f"raw/{t.name}.parquet" for t in tables if isinstance(t.table, Path)}
        found = 0
        for file in files:
            plans.append(_plan(folder, file, by_path[file], m, ctx, _Meta(names, problems, tasks)))
            found += len(plans[-1].spans)
        declared = info.get("total_episodes")
        if isinstance(declared, int) and not isinstance(declared, bool) and declared != found:
            warnings.append(f"{folder}: meta/info.json declares total_episodes {declared}, the data files hold {found}; "
                            "the dataset may be incomplete (missing episode files)")
        rates.append(float(info.get("fps") or 0) or None)
    rate = rates[0] if rates and all(r == rates[0] for r in rates) else None
    episodes = EpisodeStream(sum(len(p.spans) for p in plans), lambda: (ep for plan in plans for ep in _episodes(plan)))
    robots = {str(info["robot_type"]) for _, info, _ in datasets if isinstance(info.get("robot_type"), str) and info["robot_type"]}
    return ReadResult(episodes, raw, rate, warnings, robots.pop() if len(robots) == 1 else None)


class _Meta(NamedTuple):
    """What a dataset's metadata says of its features: entry names, problems with them, and the task strings."""

    names: dict[str, list[str] | None]
    problems: dict[str, str]
    tasks: dict[int, str]


class _Plan(NamedTuple):
    """How to read one data file's episodes: the checked mapping, the columns to read, and each episode's rows."""

    folder: Path
    file: Path
    raw_file: str
    m: Mapping
    ctx: ReadContext
    meta: _Meta
    available: list[str]
    numeric: list[str]  # mapped signal columns
    plain: list[str]  # time, episode, task_index
    labels: list[str]  # participant / condition columns
    spans: list[tuple[str, np.ndarray | slice]]  # episode key -> its rows (slices, in order, when the file keeps episodes whole)


def _data_files(folder: Path) -> list[Path]:
    files = [p for p in contain.folder_files(folder) if p.suffix == ".parquet" and p.relative_to(folder).parts[0] == "data"]
    if not files:
        raise InvalidInputError(f"{folder}: no data/**/*.parquet files; the dataset is incomplete")
    return files


def _rows(file: Path) -> int:
    """A data file's row count from its footer alone."""
    return int(_open(file).metadata.num_rows)


def _columns(data: dict[str, np.ndarray], plan: _Plan, ref: str, where: str
             ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The (N, k) entries of one mapping reference over the whole file, their statuses (all read) and their labels."""
    names, problems = plan.meta.names, plan.meta.problems
    parsed = parse_ref(ref)
    base = ref if ref in plan.available else parsed.base
    values = data[base]
    labels = names.get(base) or [f"{base}[{i}]" for i in range(values.shape[1])]
    if len(labels) != values.shape[1]:
        labels = [f"{base}[{i}]" for i in range(values.shape[1])]
    if base != ref and parsed.select is not None and base in problems and not parsed.select.lstrip("-").replace(":", "").isdigit():
        raise InvalidInputError(f"{where}: '{ref}' selects by name, but {problems[base]}; fix: select by index, e.g. {base}[0]")
    idx = select(parsed if base != ref else parse_ref(base), values.shape[1], names.get(base), where)
    return values[:, idx], np.zeros((len(values), len(idx)), dtype=np.int8), [labels[i] for i in idx]


def _numbers(arr: pa.Array, where: str, name: str) -> np.ndarray:
    """A numeric or fixed-size list column (one batch of it) as (N, k) float64."""
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        if len(arr) and len(flat) % len(arr):
            raise InvalidInputError(f"{where}: column {name} holds lists of different lengths; fix: map a fixed-size feature")
        return flat.reshape(len(arr), -1) if len(arr) else flat.reshape(0, 1)
    try:
        return arr.to_numpy(zero_copy_only=False).astype(np.float64)[:, None]
    except (ValueError, TypeError, pa.ArrowException):
        raise InvalidInputError(f"{where}: column {name} is not numeric ({arr.type})") from None


def _open(file: Path) -> pq.ParquetFile:
    try:
        # no pre-buffering: it caches every row group read so far, so a scan of the file would end up holding all of it
        return pq.ParquetFile(file, pre_buffer=False, buffer_size=READ_BUFFER)
    except (OSError, pa.ArrowException) as exc:
        raise InvalidInputError(f"{file}: not a readable Parquet file ({exc}); the dataset is truncated or damaged") from None


def _batches(parquet: pq.ParquetFile, file: Path, columns: list[str]) -> Iterator[pa.RecordBatch]:
    """The named columns, BATCH_ROWS rows at a time; a damaged file is an InvalidInputError naming it."""
    try:
        yield from parquet.iter_batches(batch_size=BATCH_ROWS, columns=columns)
    except (OSError, pa.ArrowException) as exc:
        raise InvalidInputError(f"{file}: not a readable Parquet file ({exc}); the dataset is truncated or damaged") from None


def _keys(parquet: pq.ParquetFile, file: Path, episode: str | None) -> list[tuple[str, np.ndarray | slice]]:
    """Each episode's rows, from the episode column alone: contiguous runs of distinct keys (LeRobot's layout) as slices."""
    rows = parquet.metadata.num_rows
    if not episode:
        return [("0", slice(0, rows))] if rows else []
    keys = _column(parquet, file, episode)
    if keys.dtype == object:  # text keys, or nulls: compared as the text they are named by
        keys = np.array([str(k) for k in keys], dtype=object)
    if not len(keys):
        return []
    starts = np.concatenate([[0], np.flatnonzero(keys[1:] != keys[:-1]) + 1])
    names = [str(k.item() if isinstance(k, np.generic) else k) for k in keys[starts]]
    if len(set(names)) < len(names):  # an episode's rows apart from each other: grouped over the whole column
        return _groups(keys)
    stops = np.append(starts[1:], len(keys))
    return [(name, slice(int(a), int(b))) for name, a, b in zip(names, starts, stops)]


def _column(parquet: pq.ParquetFile, file: Path, name: str) -> np.ndarray:
    """One column of a whole file as numpy, filled in place where its batches share a dtype (one copy of it in memory)."""
    rows = parquet.metadata.num_rows
    out: np.ndarray | None = None
    parts: list[np.ndarray] = []
    start = 0
    for batch in _batches(parquet, file, [name]):
        values = batch.column(0).to_numpy(zero_copy_only=False)
        if out is None and not parts and values.dtype != object:
            out = np.empty(rows, dtype=values.dtype)
        if out is not None and values.dtype == out.dtype:
            out[start:start + len(values)] = values
        else:  # text, nulls, or a dtype that changes between batches: gathered, then joined
            parts += [out[:start]] if out is not None else []
            out = None
            parts.append(values)
        start += len(values)
    if out is not None:
        return out
    return np.concatenate(parts) if parts else np.zeros(0)


def _plan(folder: Path, file: Path, raw_file: str, m: Mapping, ctx: ReadContext, meta: _Meta) -> _Plan:
    """Check the mapping against a data file's columns and find its episodes' rows (the episode column is read, nothing else)."""
    parquet = _open(file)
    available = parquet.schema_arrow.names
    where = str(file)
    for ref in [r for r in (m.time, m.episode) if r]:
        if ref not in available:
            raise InvalidInputError(f"{where}: the mapping names '{ref}', not a column of the data; columns: {', '.join(available)}")
    mapped = f"{where} (mapping {m.where})"
    bases: dict[str, None] = {}  # the mapped columns, in order, once each
    for name in SIGNALS:
        for ref in m.refs(name):
            base = ref if ref in available else parse_ref(ref).base
            if base not in available:
                raise InvalidInputError(f"{mapped}: the mapping names '{ref}', not a column of the data; columns: {', '.join(available)}")
            bases[base] = None
    labels = [r for r in (m.participant, m.condition) if r and r != "task"]
    for ref in labels:
        if ref not in available:
            raise InvalidInputError(f"{where}: the mapping names '{ref}' for a participant or condition, not a column; columns: "
                                    f"{', '.join(available)} (or 'task')")
    plain = [r for r in (m.time, m.episode) if r] + (["task_index"] if "task_index" in available else [])
    return _Plan(folder, file, raw_file, m, ctx, meta, available, list(bases), plain, labels, _keys(parquet, file, m.episode))


def _episodes(plan: _Plan) -> Iterator[SourceEpisode]:
    """A data file's episodes in order; a file that keeps each episode's rows together is read batch by batch, one episode held."""
    parquet = _open(plan.file)
    columns = list(dict.fromkeys(plan.numeric + plan.plain + plan.labels))
    if not all(isinstance(rows, slice) for _, rows in plan.spans):  # rows of an episode apart: the mapped columns read whole
        table = pa.Table.from_batches(list(_batches(parquet, plan.file, columns)), schema=parquet.schema_arrow.select(columns))
        for key, rows in plan.spans:
            index = np.arange(rows.start, rows.stop) if isinstance(rows, slice) else rows
            yield _episode(plan, key, index, table.take(index))
        return
    pending: list[pa.RecordBatch] = []
    start = 0  # the file row of pending's first row
    spans = iter(plan.spans)
    span = next(spans, None)
    for batch in _batches(parquet, plan.file, columns):
        pending.append(batch)
        end = start + sum(b.num_rows for b in pending)
        if span is None or span[1].stop > end:  # type: ignore[union-attr]
            continue
        table = pa.Table.from_batches(pending)
        while span is not None and span[1].stop <= end:  # type: ignore[union-attr]
            key, rows = span
            assert isinstance(rows, slice)  # checked above
            yield _episode(plan, key, np.arange(rows.start, rows.stop), table.slice(rows.start - start, rows.stop - rows.start))
            span = next(spans, None)
        cut = (span[1].start if span is not None else end) - start  # type: ignore[union-attr]
        pending, start = table.slice(cut).combine_chunks().to_batches(), start + cut


def _episode(plan: _Plan, key: str, index: np.ndarray, table: pa.Table) -> SourceEpisode:
    """One episode from its rows of the file (``index``: their row numbers in it)."""
    m, ctx, meta = plan.m, plan.ctx, plan.meta
    mapped = f"{plan.file} (mapping {m.where})"
    values = {name: _numbers(table.column(name).combine_chunks(), mapped, name) for name in plan.numeric}  # (K, k) float64
    data = {name: table.column(name).to_numpy() for name in plan.plain}  # as stored
    episode = {name: Signal(0, *joined(name, [_columns(values, plan, r, mapped) for r in refs], m, ctx))
               for name, refs in m.mapped()}
    t = data[m.time] if m.time else np.arange(len(index)) / float(m.rate or 1.0)
    seconds, _ = timebase.relative_seconds(np.asarray(t), m.time_unit if m.time else "s")
    task = meta.tasks.get(int(data["task_index"][0]), "") if "task_index" in data else ""
    text = {ref: table.column(ref)[0].as_py() for ref in plan.labels}
    who = _first(text, m.participant, task) or ctx.participant
    cond = _first(text, m.condition, task) or ctx.condition
    clock = Clock("", seconds, plan.raw_file, index, m.time or "row")
    return SourceEpisode(str(plan.folder), key, [clock], episode, constants(m, ctx.n, ctx.m), who, cond, {"source_task": task})


def _groups(keys: np.ndarray) -> list[tuple[str, np.ndarray | slice]]:
    """Each episode key (in order of first appearance) with its rows: a slice when they are contiguous, as LeRobot writes them."""
    uniques, first, codes = np.unique(keys, return_index=True, return_inverse=True)
    rank = np.argsort(first)  # unique keys by first appearance
    codes = np.argsort(rank)[codes.reshape(-1)]
    order = np.argsort(codes, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(codes, minlength=len(uniques)))])
    out: list[tuple[str, np.ndarray | slice]] = []
    for code, key in enumerate(uniques[rank]):
        rows = order[bounds[code]:bounds[code + 1]]
        whole = rows[-1] - rows[0] + 1 == len(rows)
        out.append((str(key.item() if isinstance(key, np.generic) else key), slice(int(rows[0]), int(rows[-1]) + 1) if whole else rows))
    return out


def _first(text: dict[str, Any], ref: str | None, task: str) -> str:
    """The participant or condition of an episode: its first row's value of column ``ref`` (or the source's task string)."""
    if not ref:
        return ""
    if ref == "task":
        return task
    return str(text[ref])
