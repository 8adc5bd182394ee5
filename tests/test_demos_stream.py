"""The streamed demos writer against the whole-dataset one: the same bytes in every file, whatever the row groups and episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts import demos_stream
from midle_cli.artifacts.demos import DemosData
from midle_cli.artifacts.demos_stream import DemosStream
from midle_cli.errors import InvalidInputError
from midle_cli.stages import ingest as ingest_stage
from midle_cli.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data/examples"
VECTORS = ("observation.state", "observation.next_state", "action", "assist.action", "action.executed", "observation.goal")


def files(folder: Path) -> dict[str, bytes]:
    """Every file of an artifact but its manifest (which holds when it was made)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def whole_dataset(cols: dict[str, list[np.ndarray]], episodes: dict, lengths: list[int], task, fps: float) -> DemosData:
    """Every frame of the episodes in memory at once: the reference the streamed writer must match."""
    E, N = len(lengths), int(sum(lengths))
    frame_index = np.concatenate([np.arange(k) for k in lengths]) if lengths else np.zeros(0, dtype=np.int64)
    frames: dict[str, np.ndarray] = {
        "index": np.arange(N), "episode_index": np.repeat(np.arange(E), lengths), "frame_index": frame_index,
        "timestamp": frame_index / fps, "task_index": np.zeros(N, dtype=np.int64),
        "next.done": np.concatenate([np.arange(k) == k - 1 for k in lengths]) if lengths else np.zeros(0, dtype=bool),
    }
    for feature, parts in cols.items():
        width = task.n if feature.startswith("observation") else task.m
        frames[feature] = np.concatenate(parts) if parts else np.zeros((0, width))
    return DemosData(frames, episodes, {}, fps, {})


class WholeWriter:
    """The stream's interface over the whole-dataset path: frames gathered, then assembled and written by demos.write."""

    def __init__(self, folder: Path, source: str) -> None:
        self.folder, self.source, self.blocks = folder, source, []

    def add(self, block: dict[str, np.ndarray]) -> None:
        self.blocks.append(block)

    def close(self, data: DemosData) -> dict:
        task = TASKS["robot-arm"]()
        cols = {name: [b[name] for b in self.blocks] for name in self.blocks[0]}
        whole = whole_dataset(cols, data.episodes, [len(b["action"]) for b in self.blocks], task, data.fps)
        return demos_io.write(self.folder, whole._replace(names=data.names, midle=data.midle), self.source)


def small_row_groups(monkeypatch, rows: int) -> None:
    """Row groups of ``rows`` rows in both writers, so that a small dataset spans several."""
    monkeypatch.setattr(demos_stream, "ROW_GROUP", rows)
    write_table = pq.write_table

    def whole(table, where, **kw):
        return write_table(table, where, **({"row_group_size": rows} if "data/" in str(where) else {}), **kw)

    monkeypatch.setattr(demos_io.pq, "write_table", whole)


def synthetic(lengths: list[int], widths: dict[str, int], seed: int) -> tuple[dict[str, list[np.ndarray]], dict]:
    rng = np.random.default_rng(seed)
    blocks = {name: [rng.standard_normal((k, w)) * 10 ** rng.uniform(-3, 3) + rng.uniform(-5, 5) for k in lengths]
              for name, w in widths.items()}
    E = len(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).tolist()
    episodes = {"episode_index": list(range(E)), "tasks": [["b" if e % 3 else "a"] for e in range(E)], "length": lengths,
                "data/chunk_index": [0] * E, "data/file_index": [0] * E, "dataset_from_index": starts,
                "dataset_to_index": [a + k for a, k in zip(starts, lengths)], "meta/episodes/chunk_index": [0] * E,
                "meta/episodes/file_index": [0] * E, "task": ["robot-arm"] * E, "learner": [""] * E, "participant": ["p"] * E,
                "condition": [""] * E, "seed": [-1] * E, "theta_star": [[0.1, 0.2]] * E}
    return blocks, episodes


@pytest.mark.parametrize(("lengths", "row_group", "m"), [([5, 1, 17, 40, 3, 9], 8, 3), ([120, 7, 64], 64, 1), ([30] * 4, None, 3)])
def test_streamed_files_are_byte_for_byte_the_whole_dataset_writers(tmp_path, monkeypatch, lengths, row_group, m) -> None:
    if row_group:
        small_row_groups(monkeypatch, row_group)
    widths = {name: 3 if name.startswith("observation") else m for name in VECTORS}
    blocks, episodes = synthetic(lengths, widths, seed=len(lengths))
    names = {name: [f"{name}{i}" for i in range(w)] for name, w in widths.items()}
    midle = {"task": {"name": "robot-arm", "n": 3, "m": m}, "theta_names": ["a", "b"]}
    stream_dir, whole_dir = tmp_path / "stream", tmp_path / "whole"
    stream_dir.mkdir(), whole_dir.mkdir()
    stream = DemosStream(stream_dir, "s")
    for e in range(len(lengths)):
        stream.add({name: blocks[name][e] for name in VECTORS})
    got = stream.close(DemosData({}, dict(episodes), names, 20.0, midle))
    task = TASKS["robot-arm"]()
    whole = whole_dataset({k: v for k, v in blocks.items()}, dict(episodes), lengths, task, 20.0)
    want = demos_io.write(whole_dir, whole._replace(names=names, midle=midle), "w")
    assert got == want
    a, b = files(stream_dir), files(whole_dir)
    assert list(a) == list(b) and not (stream_dir / demos_stream.SPILL).exists()
    assert [k for k in a if a[k] != b[k]] == []
    groups = pq.ParquetFile(stream_dir / "data/chunk-000/file-000.parquet").metadata.num_row_groups
    assert groups == (-(-sum(lengths) // row_group) if row_group else 1)
    stats = json.loads(a["meta/stats.json"])  # against a plain float64 reference, not only the other writer
    ref = np.concatenate(blocks["action"])
    assert np.allclose(stats["action"]["std"], ref.std(0), rtol=1e-12) and stats["action"]["count"] == [sum(lengths)]


def test_a_value_beyond_float32_is_refused_naming_its_row_over_the_whole_dataset(tmp_path) -> None:
    stream = DemosStream(tmp_path, "logs.csv")
    ok = {name: np.zeros((4, 3)) for name in VECTORS}
    stream.add(ok)
    bad = {**ok, "action": np.array([[0.0, 0, 0], [0, 1e39, 0], [0, 0, 0], [0, 0, 0]])}
    with pytest.raises(InvalidInputError, match=r"^logs.csv: frame column 'action' has values beyond the float32 range .* \(first at row 5\)"):
        stream.add(bad)


@pytest.mark.parametrize("log", ["lerobot", "csv", "hdf5"])
def test_an_ingest_streamed_gives_the_bytes_and_id_of_the_whole_dataset_path(cli, tmp_path, monkeypatch, log) -> None:
    args = {"lerobot": [str(EXAMPLES / "lerobot/arm_v21"), "--mapping", str(EXAMPLES / "lerobot/mapping.toml")],
            "csv": [str(EXAMPLES / "csv/arm_study.csv"), "--mapping", str(EXAMPLES / "csv/mapping.toml"), "--fps", "5"],
            "hdf5": [str(EXAMPLES / "hdf5/robomimic_arm.hdf5"), "--mapping", str(EXAMPLES / "hdf5/robomimic.toml")]}[log]
    if log == "hdf5":
        pytest.importorskip("h5py")
    small_row_groups(monkeypatch, 50)
    from midle_cli.ingest import lerobot

    monkeypatch.setattr(lerobot, "BATCH_ROWS", 7)  # episodes end inside batches and span several

    def run(store: Path) -> dict:
        result = cli("ingest", *args, "--task", "robot-arm", "--store", str(store), "--json")
        assert result.exit_code == 0, result.stderr
        return json.loads(result.stdout)

    streamed = run(tmp_path / "a")
    monkeypatch.setattr(ingest_stage, "DemosStream", WholeWriter)
    whole = run(tmp_path / "b")
    assert streamed["artifact"]["id"] == whole["artifact"]["id"] and streamed["frames"] == whole["frames"] > 100
    a, b = files(Path(streamed["artifact"]["path"])), files(Path(whole["artifact"]["path"]))
    assert list(a) == list(b) and [k for k in a if a[k] != b[k]] == []
    assert {k: v for k, v in streamed.items() if k != "artifact"} == {k: v for k, v in whole.items() if k != "artifact"}
