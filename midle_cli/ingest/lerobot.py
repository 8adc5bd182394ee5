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
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import contain, timebase
from midle_cli.ingest.mapping import SIGNALS, Mapping
from midle_cli.ingest.source import (
    Clock,
    RawTable,
    ReadContext,
    ReadResult,
    Signal,
    SourceEpisode,
    constants,
    parse_ref,
    select,
    shape_signal,
)

VERSIONS = ("v2.0", "v2.1", "v3.0")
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
    """Read LeRobot dataset folders into source episodes."""
    episodes: list[SourceEpisode] = []
    raw: list[RawTable] = []
    rates, warnings = [], []
    for k, folder in enumerate(paths):
        info = _info(folder)
        m = mapping.with_defaults(time="timestamp", episode="episode_index", state="observation.state", command="action")
        names, problems = {}, {}
        for key, feature in info["features"].items():
            if isinstance(feature, dict) and feature.get("dtype") not in ("video", "image"):
                names[key], problem = flat_names(key, feature)
                if problem:
                    problems[key] = problem
        warnings += [f"{folder}: {p}" for p in problems.values()]
        tasks = _tasks(folder, info["codebase_version"])
        files = [p for p in contain.folder_files(folder) if p.suffix == ".parquet" and p.relative_to(folder).parts[0] == "data"]
        if not files:
            raise InvalidInputError(f"{folder}: no data/**/*.parquet files; the dataset is incomplete")
        tables = _raw(folder, k)
        raw += tables
        by_path = {t.table: f"raw/{t.name}.parquet" for t in tables if isinstance(t.table, Path)}
        found = 0
        for file in files:
            read = _file_episodes(folder, file, by_path[file], m, ctx, names, problems, tasks)
            episodes += read
            found += len(read)
        declared = info.get("total_episodes")
        if isinstance(declared, int) and not isinstance(declared, bool) and declared != found:
            warnings.append(f"{folder}: meta/info.json declares total_episodes {declared}, the data files hold {found}; "
                            "the dataset may be incomplete (missing episode files)")
        rates.append(float(info.get("fps") or 0) or None)
    rate = rates[0] if rates and all(r == rates[0] for r in rates) else None
    return ReadResult(episodes, raw, rate, warnings)


def _columns(table: pa.Table, ref: str, names: dict[str, list[str] | None], problems: dict[str, str], where: str,
             rows: np.ndarray) -> tuple[np.ndarray, list[str]]:
    parsed = parse_ref(ref)
    base = ref if ref in table.column_names else parsed.base
    if base not in table.column_names:
        raise InvalidInputError(f"{where}: the mapping names '{ref}', not a column of the data; columns: {', '.join(table.column_names)}")
    values = _numbers(table.column(base), where, base)[rows]
    labels = names.get(base) or [f"{base}[{i}]" for i in range(values.shape[1])]
    if len(labels) != values.shape[1]:
        labels = [f"{base}[{i}]" for i in range(values.shape[1])]
    if base != ref and parsed.select is not None and base in problems and not parsed.select.lstrip("-").replace(":", "").isdigit():
        raise InvalidInputError(f"{where}: '{ref}' selects by name, but {problems[base]}; fix: select by index, e.g. {base}[0]")
    idx = select(parsed if base != ref else parse_ref(base), values.shape[1], names.get(base), where)
    return values[:, idx], [labels[i] for i in idx]


def _numbers(column: pa.ChunkedArray, where: str, name: str) -> np.ndarray:
    arr = column.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        if len(arr) and len(flat) % len(arr):
            raise InvalidInputError(f"{where}: column {name} holds lists of different lengths; fix: map a fixed-size feature")
        return flat.reshape(len(arr), -1) if len(arr) else flat.reshape(0, 1)
    try:
        return arr.to_numpy(zero_copy_only=False).astype(np.float64)[:, None]
    except (ValueError, TypeError, pa.ArrowException):
        raise InvalidInputError(f"{where}: column {name} is not numeric ({arr.type})") from None


def _file_episodes(folder: Path, file: Path, raw_file: str, m: Mapping, ctx: ReadContext, names: dict[str, list[str] | None],
                   problems: dict[str, str], tasks: dict[int, str]) -> list[SourceEpisode]:
    try:
        table = pq.read_table(file)
    except (OSError, pa.ArrowException) as exc:
        raise InvalidInputError(f"{file}: not a readable Parquet file ({exc}); the dataset is truncated or damaged") from None
    where = str(file)
    for ref in [r for r in (m.time, m.episode) if r]:
        if ref not in table.column_names:
            columns = ", ".join(table.column_names)
            raise InvalidInputError(f"{where}: the mapping names '{ref}', not a column of the data; columns: {columns}")
    ep_col = table.column(m.episode).to_numpy() if m.episode else np.zeros(table.num_rows, dtype=np.int64)
    task_col = table.column("task_index").to_numpy() if "task_index" in table.column_names else None
    fixed = constants(m, ctx.n, ctx.m)
    out = []
    for key in dict.fromkeys(ep_col.tolist()):
        rows = np.flatnonzero(ep_col == key)
        t = table.column(m.time).to_numpy()[rows] if m.time else np.arange(len(rows)) / float(m.rate or 1.0)
        seconds, _ = timebase.relative_seconds(np.asarray(t), m.time_unit if m.time else "s")
        signals = {}
        for name in SIGNALS:
            refs = m.refs(name)
            if not refs:
                continue
            parts = [_columns(table, r, names, problems, f"{where} (mapping {m.where})", rows) for r in refs]
            values = np.concatenate([p[0] for p in parts], 1)
            labels = [label for p in parts for label in p[1]]
            values, status, labels = shape_signal(name, values, np.zeros(values.shape, dtype=np.int8), m.spec(name),
                                                  ctx.dims()[name], labels, m.where)
            signals[name] = Signal(0, values, status, labels)
        task = tasks.get(int(task_col[rows[0]]), "") if task_col is not None else ""
        who = _first(table, m.participant, rows, task, where) or ctx.participant
        cond = _first(table, m.condition, rows, task, where) or ctx.condition
        clock = Clock("", seconds, raw_file, rows, m.time or "row")
        out.append(SourceEpisode(str(folder), str(key), [clock], signals, fixed, who, cond, {"source_task": task}))
    return out


def _first(table: pa.Table, ref: str | None, rows: np.ndarray, task: str, where: str) -> str:
    """The participant or condition of an episode: its first row's value of column ``ref`` (or the source's task string)."""
    if not ref:
        return ""
    if ref == "task":
        return task
    if ref not in table.column_names:
        raise InvalidInputError(f"{where}: the mapping names '{ref}' for a participant or condition, not a column; columns: "
                                f"{', '.join(table.column_names)} (or 'task')")
    return str(table.column(ref)[int(rows[0])].as_py())
