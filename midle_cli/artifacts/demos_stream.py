"""Write a ``demos`` artifact episode by episode in bounded memory, byte for byte what ``demos.write`` writes of the whole.

``demos.write`` holds every frame in memory; an ingest of millions of source rows cannot. The
stream keeps each episode's float64 vector columns in a spill file inside the build folder
(removed before publishing) and the running sums, minima and maxima of each column. Closing
writes the frames in row groups of ROW_GROUP rows, the size ``pyarrow.parquet.write_table``
cuts a whole table into, so the file's bytes are the same; the frame counters (index,
episode_index, frame_index, timestamp, task_index, next.done) are rebuilt from the episode
lengths. The statistics are numpy's, reproduced exactly: numpy sums an (N, k) column over its
rows one row after the other (k > 1), so a sum carried from one block into the next is the
same sum, and the standard deviation takes a second pass over the spill; a one-entry column
(numpy sums it pairwise) and the counters are summed whole, one column at a time.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import IO, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from midle_cli.artifacts.demos import STATS, DemosData, column, column_stats, value_problems, write_meta
from midle_cli.artifacts.schemas import load_schema
from midle_cli.errors import InvalidInputError

ROW_GROUP = 1024 * 1024  # rows per Parquet row group: pyarrow's default, so a streamed file matches a whole-table write
SPILL = ".spill"  # folder of the build holding the float64 vector columns until close
COUNTERS = ("index", "episode_index", "frame_index", "timestamp", "task_index", "next.done")


class _Column:
    """One vector column's spill file and running statistics (sum carried row after row, as numpy sums over rows)."""

    def __init__(self, path: Path, width: int) -> None:
        self.path, self.width = path, width
        self.fh: IO[bytes] = open(path, "wb")
        self.sum: np.ndarray | None = None  # (k,)
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def add(self, values: np.ndarray) -> None:
        """Append (K, k) float64 values: to the spill, and to the running sum, min and max."""
        self.fh.write(values.tobytes())
        block = values if self.sum is None else np.concatenate([self.sum[None], values])  # the carried sum is row 0
        self.sum = block.sum(0)
        low, high = values.min(0), values.max(0)
        self.min = low if self.min is None else np.minimum(self.min, low)
        self.max = high if self.max is None else np.maximum(self.max, high)

    def read(self, fh: IO[bytes], rows: int) -> np.ndarray:
        """The next ``rows`` rows of the spill, (rows, k) float64."""
        return np.fromfile(fh, dtype=np.float64, count=rows * self.width).reshape(rows, self.width)


class DemosStream:
    """A demos dataset written one episode at a time into a build folder; ``close`` writes every file."""

    def __init__(self, folder: Path, source: str) -> None:
        self.folder, self.source = folder, source
        (folder / SPILL).mkdir()
        schema = load_schema("demos")
        self.dtypes = {c["name"]: c["dtype"] for c in schema["frame_columns"]}
        self.order = [c["name"] for c in schema["frame_columns"]]
        self.columns: dict[str, _Column] = {}
        self.lengths: list[int] = []
        self.per_episode: list[dict[str, dict[str, list[float]]]] = []

    @property
    def frames(self) -> int:
        """Frames added so far."""
        return int(sum(self.lengths))

    def add(self, vectors: dict[str, np.ndarray]) -> None:
        """One episode's vector columns (observation.state, action, ...), each (K, k) float64, checked like demos.write checks."""
        first = self.frames
        problems = [p for name, v in vectors.items() for p in value_problems(name, v, self.dtypes[name], first)]
        if problems:
            raise InvalidInputError(f"{self.source}: " + "; ".join(problems[:6]))
        for name, values in vectors.items():
            values = np.ascontiguousarray(values, dtype=np.float64)
            if name not in self.columns:
                self.columns[name] = _Column(self.folder / SPILL / f"{len(self.columns)}.f8", values.shape[1])
            self.columns[name].add(values)
        self.per_episode.append({name: column_stats(v) for name, v in vectors.items()})
        self.lengths.append(len(next(iter(vectors.values()))))

    def close(self, data: DemosData) -> dict[str, Any]:
        """Write the frames, episodes, tasks, info and stats (``data`` holds the episodes table, names, fps and midle block)."""
        for col in self.columns.values():
            col.fh.close()
        texts = [t[0] if t else name for t, name in zip(data.episodes["tasks"], data.episodes["task"])]
        tasks = sorted(set(texts))
        task_of = np.array([tasks.index(t) for t in texts], dtype=np.int64)  # (E,)
        lengths = np.asarray(self.lengths, dtype=np.int64)
        names = [n for n in self.order if n in COUNTERS or n in self.columns]
        totals = self._write_frames(names, lengths, task_of, data.fps)
        totals.update({n: column_stats(self._whole_counter(n, lengths, task_of, data.fps)) for n in COUNTERS[:5]})
        numeric = [n for n in names if self.dtypes[n] != "bool"]
        episodes = dict(data.episodes)
        per_episode = self._counter_stats(lengths, task_of, data.fps)
        for n in numeric:
            rows = per_episode if n in COUNTERS else self.per_episode
            for stat in STATS:
                episodes[f"stats/{n}/{stat}"] = [row[n][stat] for row in rows]
        features = {n: self._feature(n, data) for n in names}
        shutil.rmtree(self.folder / SPILL)
        return write_meta(self.folder, data, episodes, tasks, features, {n: totals[n] for n in numeric}, self.frames)

    def _feature(self, name: str, data: DemosData) -> dict[str, Any]:
        if name in self.columns:
            return {"dtype": self.dtypes[name], "shape": [self.columns[name].width], "names": data.names.get(name)}
        return {"dtype": self.dtypes[name], "shape": [1], "names": None}

    def _counter(self, name: str, a: int, b: int, lengths: np.ndarray, task_of: np.ndarray, fps: float) -> np.ndarray:
        """Rows a..b-1 of a frame counter, as the whole-dataset writer builds it from the episode lengths."""
        rows = np.arange(a, b)
        if name == "index":
            return rows
        ends = np.cumsum(lengths)
        episode = np.searchsorted(ends, rows, side="right")  # (b - a,)
        frame = rows - (ends - lengths)[episode]
        return {"episode_index": episode, "frame_index": frame, "timestamp": frame / fps, "task_index": task_of[episode],
                "next.done": frame == lengths[episode] - 1}[name]

    def _whole_counter(self, name: str, lengths: np.ndarray, task_of: np.ndarray, fps: float) -> np.ndarray:
        """A frame counter over all rows, made as float64 at once (its integers are exact), so its statistics need no copy."""
        if name == "index":
            return np.arange(self.frames, dtype=np.float64)
        if name in ("episode_index", "task_index"):
            per = np.arange(len(lengths), dtype=np.float64) if name == "episode_index" else task_of.astype(np.float64)
            return np.repeat(per, lengths)
        frame = np.empty(self.frames)  # (N,) frame within its episode
        start = 0
        for k in lengths.tolist():
            frame[start:start + k] = np.arange(k)
            start += k
        return frame if name == "frame_index" else np.divide(frame, fps, out=frame)

    def _counter_stats(self, lengths: np.ndarray, task_of: np.ndarray, fps: float) -> list[dict[str, dict[str, list[float]]]]:
        """Per episode, the statistics of its counters (over that episode's rows only)."""
        out, start = [], 0
        for e, k in enumerate(lengths.tolist()):
            frame = np.arange(k)
            out.append({"index": column_stats(np.arange(start, start + k)), "episode_index": column_stats(np.full(k, e)),
                        "frame_index": column_stats(frame), "timestamp": column_stats(frame / fps),
                        "task_index": column_stats(np.full(k, task_of[e]))})
            start += k
        return out

    def _write_frames(self, names: list[str], lengths: np.ndarray, task_of: np.ndarray, fps: float) -> dict[str, Any]:
        """The frames file in row groups of ROW_GROUP rows, and the vector columns' statistics (the std from this pass)."""
        N = self.frames
        mean = {n: c.sum / N for n, c in self.columns.items() if c.sum is not None}
        squares: dict[str, np.ndarray] = {}
        handles = {n: open(c.path, "rb") for n, c in self.columns.items()}
        writer: pq.ParquetWriter | None = None
        path = self.folder / load_schema("demos")["files"]["data"]
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            for a in range(0, N, ROW_GROUP):
                b = min(a + ROW_GROUP, N)
                arrays: dict[str, pa.Array] = {}
                for n in names:
                    if n not in self.columns:
                        arrays[n] = column(self._counter(n, a, b, lengths, task_of, fps), self.dtypes[n])
                        continue
                    values = self.columns[n].read(handles[n], b - a)
                    arrays[n] = column(values, self.dtypes[n])
                    x = np.subtract(values, mean[n][None], out=values)  # in place: one float64 block per column at a time
                    x = np.multiply(x, x, out=x)
                    squares[n] = x.sum(0) if n not in squares else np.concatenate([squares[n][None], x]).sum(0)
                    del values, x
                table = pa.table(arrays)
                writer = writer or pq.ParquetWriter(path, table.schema)
                writer.write_table(table)
                del table, arrays
                pa.default_memory_pool().release_unused()  # hand the row group's buffers back before the next one
        finally:
            for fh in handles.values():
                fh.close()
            if writer is not None:
                writer.close()
        return {n: self._totals(n, squares[n], N) for n in self.columns}

    def _totals(self, name: str, squares: np.ndarray, N: int) -> dict[str, list[float]]:
        col = self.columns[name]
        if col.width == 1:  # numpy sums a one-entry column pairwise: sum it whole, as demos.write does
            return column_stats(np.fromfile(col.path, dtype=np.float64))
        assert col.sum is not None and col.min is not None and col.max is not None  # set by the first add
        return {"min": col.min.tolist(), "max": col.max.tolist(), "mean": (col.sum / N).tolist(),
                "std": np.sqrt(squares / N).tolist(), "count": [N]}
