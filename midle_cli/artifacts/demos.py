"""Read and write ``demos`` artifacts: LeRobot v3.0 datasets without videos.

The layout and columns are described once, in ``schemas/demos.schema.json``; the writer
checks every column against it before writing anything, the reader after reading, and both
collect all problems into one error.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.artifacts.schemas import load_schema
from midle_cli.artifacts.task_record import TaskRecord, first_difference
from midle_cli.errors import ArtifactError, InvalidInputError
from midle_cli.tasks import Task

CODEBASE_VERSION = "v3.0"
STATS = ("min", "max", "mean", "std", "count")
FLOAT32_MAX = float(np.finfo(np.float32).max)


class DemosData(NamedTuple):
    """A demos dataset in memory."""

    frames: dict[str, np.ndarray]  # column -> (N,) scalars or (N, k) vectors
    episodes: dict[str, list[Any]]  # column -> one value per episode
    names: dict[str, list[str]]  # vector column -> entry names
    fps: float
    midle: dict[str, Any]  # task / learner / alpha / theta_names (schema: info_midle)

    @property
    def num_frames(self) -> int:
        """Total frames."""
        return int(len(self.frames["index"]))

    @property
    def num_episodes(self) -> int:
        """Total episodes."""
        return int(len(self.episodes["episode_index"]))


def midle_info(task: Task, config: dict[str, Any], alpha: float | None) -> dict[str, Any]:
    """The 'midle' block of meta/info.json: what fit and report need to rebuild the task."""
    return {
        "task": TaskRecord.of(task).to_json(),
        "learner": config.get("learner"),
        "alpha": alpha,
        "physics": config["simulate"].get("physics", "linear") if "simulate" in config else None,
        "robot": config["simulate"].get("robot") if "simulate" in config else None,
        "theta_names": list(task.layout.names),
    }


def feature_names(task: Task) -> dict[str, list[str]]:
    """Names of the entries of each vector column: a task file's own state and command names, else the built-in tasks'."""
    state = ["psi", "omega"] if task.n == 2 else ["x", "y", "z"]
    command = [f"u_{s}" for s in state[: task.m]] if task.m > 1 else ["u"]
    own_state, own_command = getattr(task, "state_names", ()), getattr(task, "command_names", ())
    if len(own_state) == task.n and len(own_command) == task.m:
        state, command = list(own_state), list(own_command)
    return {
        "observation.state": state, "observation.next_state": state, "observation.goal": state,
        "action": command, "assist.action": command, "action.executed": command,
        "learner.theta": list(task.layout.names),
    }


def _schema() -> dict[str, Any]:
    return load_schema("demos")


def validate(data: DemosData, source: str) -> None:
    """Check columns, dtypes, shapes and index consistency; raise one InvalidInputError listing all problems."""
    problems: list[str] = []
    task = data.midle.get("task", {})
    sizes = {"n": int(task.get("n", 0)), "m": int(task.get("m", 0)), "d": len(data.midle.get("theta_names", []))}
    N = len(data.frames.get("index", []))
    for col in _schema()["frame_columns"]:
        name = col["name"]
        if name not in data.frames:
            if col["required"]:
                problems.append(f"frame column '{name}' is missing")
            continue
        arr = data.frames[name]
        want = () if col["shape"] == "scalar" else (sizes[col["shape"]],)
        if arr.shape != (N, *want):
            problems.append(f"frame column '{name}': expected shape {(N, *want)}, got {arr.shape}")
        else:
            problems += value_problems(name, arr, col["dtype"])
    for col in _schema()["episode_columns"]:
        if col["required"] and col["name"] not in data.episodes:
            problems.append(f"episode column '{col['name']}' is missing")
    if not problems:
        problems += _index_problems(data)
    if problems:
        raise InvalidInputError(f"{source}: " + "; ".join(problems[:6]) + (f" (+{len(problems) - 6} more)" if len(problems) > 6 else ""))


def value_problems(name: str, arr: np.ndarray, dtype: str, first_row: int = 0) -> list[str]:
    """The problem of a frame column's values (NaN/inf, beyond float32), naming the first bad row (rows from ``first_row``)."""
    N = len(arr)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        row = first_row + int(np.argwhere(~np.isfinite(arr.reshape(N, -1)).all(-1))[0, 0])
        return [f"frame column '{name}' has NaN/inf values (first at row {row})"]
    if dtype == "float32" and arr.size and np.abs(arr).max() > FLOAT32_MAX:
        row = first_row + int(np.argwhere((np.abs(arr.reshape(N, -1)) > FLOAT32_MAX).any(-1))[0, 0])
        return [f"frame column '{name}' has values beyond the float32 range ±{FLOAT32_MAX:.3g} it is stored in "
                f"(first at row {row}); fix: check the units, or a [scale] in the mapping"]
    return []


def _index_problems(data: DemosData) -> list[str]:
    f, e = data.frames, data.episodes
    N, E = data.num_frames, data.num_episodes
    problems = []
    if N == 0 or E == 0:
        return [f"the dataset is empty ({E} episodes, {N} frames); fix: give demos with at least one episode"]
    if not np.array_equal(f["index"], np.arange(N)):
        problems.append("'index' is not 0..N-1 in order")
    lengths = np.asarray(e["length"])
    starts = np.asarray(e["dataset_from_index"])
    if int(lengths.sum()) != N or not np.array_equal(starts, np.concatenate([[0], np.cumsum(lengths)[:-1]])):
        problems.append("episode lengths / dataset_from_index do not tile the frames")
    else:
        expect_ep = np.repeat(np.asarray(e["episode_index"]), lengths)
        expect_frame = np.concatenate([np.arange(k) for k in lengths])
        if not np.array_equal(f["episode_index"], expect_ep):
            problems.append("'episode_index' of frames does not match the episodes table")
        if not np.array_equal(f["frame_index"], expect_frame):
            problems.append("'frame_index' does not count 0.. within each episode")
        if (lengths < 1).any():
            problems.append("an episode has no frames")
    return problems


def column(values: np.ndarray, dtype: str) -> pa.Array:
    """A frame column as stored: scalars as ``dtype``, (N, k) vectors as fixed-size lists of ``dtype``, and (N, 1) vectors as
    scalars, as LeRobot stores a feature of shape [1] (its loader casts the column to a scalar type)."""
    if values.ndim == 1 or values.shape[1] == 1:
        flat = values.reshape(len(values))
        return pa.array(flat.astype(dtype) if dtype != "bool" else flat.astype(bool))
    flat = pa.array(values.astype(dtype).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _feature(col: dict[str, Any], data: DemosData) -> dict[str, Any]:
    arr = data.frames[col["name"]]
    shape = [1] if arr.ndim == 1 else [int(arr.shape[1])]
    return {"dtype": col["dtype"], "shape": shape, "names": data.names.get(col["name"]) if arr.ndim > 1 else None}


def column_stats(values: np.ndarray) -> dict[str, list[float]]:
    """min, max, mean, std and count of a column over its rows (per entry of a vector column), as LeRobot keeps them."""
    v = values.reshape(len(values), -1).astype(np.float64, copy=False)  # read only: a float64 column needs no copy
    return {
        "min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
        "std": v.std(0).tolist(), "count": [int(len(v))],
    }


def write(folder: Path, data: DemosData, source: str = "demos") -> dict[str, Any]:
    """Validate and write a dataset into ``folder``; returns its summary (episodes, frames, fps)."""
    validate(data, source)
    schema = _schema()
    texts = [t[0] if t else name for t, name in zip(data.episodes["tasks"], data.episodes["task"])]
    tasks = sorted(set(texts))
    per_episode_task = np.array([tasks.index(t) for t in texts], dtype=np.int64)
    frames_in = {**data.frames, "task_index": per_episode_task[np.asarray(data.frames["episode_index"], dtype=np.int64)]}
    data = data._replace(frames=frames_in)
    columns = [c for c in schema["frame_columns"] if c["name"] in data.frames]
    frames = pa.table({c["name"]: column(data.frames[c["name"]], c["dtype"]) for c in columns})
    numeric = [c for c in columns if c["dtype"] != "bool"]
    episodes = dict(data.episodes)
    bounds = zip(data.episodes["dataset_from_index"], data.episodes["length"])
    per_episode = [{c["name"]: column_stats(data.frames[c["name"]][a : a + k]) for c in numeric} for a, k in bounds]
    for c in numeric:
        for stat in STATS:
            episodes[f"stats/{c['name']}/{stat}"] = [s[c["name"]][stat] for s in per_episode]
    files = schema["files"]
    (folder / files["data"]).parent.mkdir(parents=True, exist_ok=True)  # write_meta makes the folders of the other files
    pq.write_table(frames, folder / files["data"])
    totals = {c["name"]: column_stats(data.frames[c["name"]]) for c in numeric}
    features = {c["name"]: _feature(c, data) for c in columns}
    return write_meta(folder, data._replace(frames={}), episodes, tasks, features, totals, data.num_frames)


def write_meta(folder: Path, data: DemosData, episodes: dict[str, list[Any]], tasks: list[str], features: dict[str, Any],
               stats: dict[str, Any], frames: int) -> dict[str, Any]:
    """Every file but the frames: the episodes table (with its stats columns), the tasks, meta/info.json and meta/stats.json."""
    files = _schema()["files"]
    for rel in files.values():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(episodes), folder / files["episodes"])
    # LeRobot v3.0 indexes meta/tasks.parquet by the task string (a pandas index) and looks a frame's task up by position
    import pandas as pd

    index = pd.Index(tasks, name="task", dtype=object)
    tasks_t = pa.Table.from_pandas(pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)}, index=index))
    pq.write_table(tasks_t, folder / files["tasks"])
    E, N = data.num_episodes, frames
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type(data.midle),
        "total_episodes": E,
        "total_frames": N,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": data.fps,
        "splits": {"train": f"0:{E}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": features,
        "midle": data.midle,
    }
    (folder / files["info"]).write_text(json.dumps(info, indent=2) + "\n")
    (folder / files["stats"]).write_text(json.dumps(stats, indent=2) + "\n")
    return {"episodes": E, "frames": N, "fps": data.fps}


def robot_type(midle: dict[str, Any]) -> str | None:
    """The robot a demos dataset names: the source's own (LeRobot's robot_type, ingested), a task file's label, else the task."""
    task = midle.get("task", {})
    found = midle.get("ingest", {}).get("robot_type") or (task.get("label") if task.get("name") == "linear" else None) or task.get("name")
    return None if found is None else str(found)


def _to_numpy(column: pa.ChunkedArray) -> np.ndarray:
    arr = column.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type):
        flat = arr.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(arr), -1) if len(arr) else flat.reshape(0, 0)
    return arr.to_numpy(zero_copy_only=False)


def read_info(folder: Path) -> dict[str, Any]:
    """meta/info.json of a midle demos dataset (checked for its codebase version and 'midle' block)."""
    path = folder / _schema()["files"]["info"]
    try:
        info: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ArtifactError(f"{path}: cannot read the demos metadata ({exc}); re-run the stage that made it") from None
    if info.get("codebase_version") != CODEBASE_VERSION or "midle" not in info:
        raise InvalidInputError(
            f"{path}: expected a midle demos dataset (codebase_version {CODEBASE_VERSION} with a 'midle' key), "
            f"got codebase_version {info.get('codebase_version')!r}; "
            "fix: bring foreign LeRobot data in with `midle ingest --format lerobot`"
        )
    return info


def read(folder: Path) -> DemosData:
    """Read and validate a demos folder; raise ArtifactError/InvalidInputError naming the file."""
    files = _schema()["files"]
    info = read_info(folder)
    try:
        frames_t = pq.read_table(folder / files["data"])
        episodes_t = pq.read_table(folder / files["episodes"])
    except (OSError, pa.ArrowException) as exc:
        raise ArtifactError(f"{folder}: cannot read the demos dataset ({exc}); re-run the stage that made it") from None
    frames = {name: _to_numpy(frames_t[name]) for name in frames_t.column_names}
    for col in _schema()["frame_columns"]:  # a vector of one entry is stored as a scalar (LeRobot's shape [1])
        if col["shape"] != "scalar" and frames.get(col["name"], np.zeros((0, 0))).ndim == 1:
            frames[col["name"]] = frames[col["name"]][:, None]
    episodes = {name: episodes_t[name].to_pylist() for name in episodes_t.column_names if not name.startswith("stats/")}
    names = {k: v["names"] for k, v in info["features"].items() if v.get("names")}
    data = DemosData(frames, episodes, names, float(info["fps"]), info["midle"])
    validate(data, str(folder))
    return data


def concatenate(parts: list[DemosData], ids: list[str]) -> DemosData:
    """Several demos of one task as one dataset: episodes in order, those of each later part numbered on after the last.

    Frame columns are the ones every part has; an episode column some part lacks is None there.
    The task and rate must agree; the first part's 'midle' block (learner, robot, alpha) is kept.
    """
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    for data, aid in zip(parts[1:], ids[1:]):
        if data.midle["task"] != first.midle["task"] or data.fps != first.fps:
            key = first_difference(data.midle["task"], first.midle["task"]) or "fps"
            raise InvalidInputError(
                f"demos {aid} ({data.midle['task']['name']}, {data.fps:g} fps) cannot be pooled with demos {ids[0]} "
                f"({first.midle['task']['name']}, {first.fps:g} fps): the task's constants and the rate must be the same, and "
                f"{key} differs; fix: fit demos of one task and rate together"
            )
    columns = [c for c in first.frames if all(c in p.frames for p in parts)]
    frames = {c: np.concatenate([p.frames[c] for p in parts]) for c in columns}
    keys = list(dict.fromkeys(k for p in parts for k in p.episodes))
    episodes: dict[str, list[Any]] = {k: [] for k in keys}
    offset_frames, offset_episodes = 0, 0
    for p in parts:
        shift = {"dataset_from_index": offset_frames, "dataset_to_index": offset_frames, "episode_index": offset_episodes}
        for k in keys:
            values = p.episodes.get(k, [None] * p.num_episodes)
            episodes[k] += [v + shift[k] for v in values] if k in shift else values
        offset_frames += p.num_frames
        offset_episodes = max(episodes["episode_index"]) + 1
    frames["index"] = np.arange(len(frames["index"]), dtype=frames["index"].dtype)
    frames["episode_index"] = np.repeat(np.asarray(episodes["episode_index"], dtype=frames["episode_index"].dtype),
                                        np.asarray(episodes["length"]))
    data = DemosData(frames, episodes, first.names, first.fps, first.midle)
    validate(data, "demos " + " + ".join(ids))
    return data
