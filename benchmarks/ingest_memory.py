"""Peak memory of `midle ingest` on a large LeRobot v3.0 dataset built here (not part of `make bench`: it needs minutes).

Builds a dataset of ``--rows`` rows (robot-arm, 1,000-frame episodes, one data file, float32
``observation.state`` and ``action`` of 3 entries, written row group by row group so the build
itself stays small), then runs ``midle ingest`` under ``/usr/bin/time -v`` and prints its
maximum resident set size and the demos it wrote as one JSON line::

    python benchmarks/ingest_memory.py --rows 10000000 --work /tmp/ingest-mem
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FRAMES = 1_000  # frames per episode
FPS = 20
EPISODES_PER_GROUP = 100  # episodes per row group written


def _vectors(values: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.astype(np.float32).reshape(-1)), values.shape[1])


def _episodes(first: int, count: int, rng: np.random.Generator) -> pa.Table:
    """``count`` episodes from ``first``: a state driven by its command toward a goal, x' = x + dt u."""
    rows = count * FRAMES
    goal = rng.uniform(-0.3, 0.3, (count, 1, 3))
    x0 = rng.uniform(-0.3, 0.3, (count, 1, 3))
    decay = np.exp(-np.arange(FRAMES) / 200.0)[None, :, None]  # (1, T, 1)
    state = goal + (x0 - goal) * decay + 0.002 * rng.standard_normal((count, FRAMES, 3))
    action = np.diff(state, axis=1, append=state[:, -1:]) * FPS
    frame = np.tile(np.arange(FRAMES), count)
    episode = np.repeat(np.arange(first, first + count), FRAMES)
    return pa.table({
        "observation.state": _vectors(state.reshape(rows, 3)), "action": _vectors(action.reshape(rows, 3)),
        "timestamp": pa.array((frame / FPS).astype(np.float32)), "frame_index": pa.array(frame),
        "episode_index": pa.array(episode), "index": pa.array(first * FRAMES + np.arange(rows)),
        "task_index": pa.array(np.zeros(rows, dtype=np.int64)),
    })


def build(root: Path, rows: int) -> None:
    """Write a LeRobot v3.0 dataset of ``rows`` rows (a multiple of FRAMES) under ``root``."""
    episodes = rows // FRAMES
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    rng = np.random.default_rng(0)
    writer = None
    for first in range(0, episodes, EPISODES_PER_GROUP):
        table = _episodes(first, min(EPISODES_PER_GROUP, episodes - first), rng)
        writer = writer or pq.ParquetWriter(root / "data" / "chunk-000" / "file-000.parquet", table.schema)
        writer.write_table(table)
    assert writer is not None
    writer.close()
    pq.write_table(pa.table({"task_index": [0], "task": ["reach"]}), root / "meta" / "tasks.parquet")
    lengths = [FRAMES] * episodes
    pq.write_table(pa.table({"episode_index": np.arange(episodes), "length": lengths}),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    vector = {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]}
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    info = {"codebase_version": "v3.0", "robot_type": "arm", "fps": FPS, "total_episodes": episodes, "total_frames": rows,
            "features": {"observation.state": vector, "action": {**vector, "names": ["vx", "vy", "vz"]},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None}, "frame_index": scalar,
                         "episode_index": scalar, "index": scalar, "task_index": scalar}}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))


def measure(dataset: Path, store: Path, midle: str) -> dict[str, object]:
    """Run ingest under /usr/bin/time -v: its exit code, peak RSS (MB) and the demos it reports."""
    cmd = ["/usr/bin/time", "-v", midle, "ingest", str(dataset), "--task", "robot-arm", "--store", str(store), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    peak = re.search(r"Maximum resident set size \(kbytes\): (\d+)", done.stderr)
    wall = re.search(r"Elapsed \(wall clock\) time.*: (\S+)", done.stderr)
    out: dict[str, object] = {"exit": done.returncode, "max_rss_mb": int(peak[1]) / 1024 if peak else None,
                              "wall": wall[1] if wall else None}
    try:
        summary = json.loads(done.stdout)
        out.update(id=summary["artifact"]["id"], frames=summary.get("frames"), episodes=summary.get("episodes"))
    except json.JSONDecodeError:
        out["stderr"] = done.stderr.strip().splitlines()[:3]
    return out


def main() -> None:
    """Build the dataset (unless it is there), ingest it into a fresh store and print one JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000_000)
    parser.add_argument("--work", type=Path, default=Path("/tmp/midle-ingest-memory"))
    parser.add_argument("--midle", default=str(Path(sys.executable).with_name("midle")))
    args = parser.parse_args()
    dataset = args.work / f"lerobot-{args.rows}"
    if not (dataset / "meta" / "info.json").is_file():
        shutil.rmtree(dataset, ignore_errors=True)
        build(dataset, args.rows)
    store = args.work / "store"
    shutil.rmtree(store, ignore_errors=True)
    result = {"rows": args.rows, "dataset_mb": round(sum(f.stat().st_size for f in dataset.rglob("*") if f.is_file()) / 2**20, 1),
              **measure(dataset, store, args.midle)}
    shutil.rmtree(store, ignore_errors=True)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
