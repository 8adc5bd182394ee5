"""`midle ingest --format lerobot`: v2.0, v2.1 and v3.0 datasets, names in every shape, bad datasets."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from midle_cli.artifacts import demos as demos_io
from midle_cli.ingest.lerobot import flat_names

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "data/examples/lerobot/arm_v21"


def _checkouts() -> list[Path]:
    """This checkout and, for a clone of a local repository, the repository it was cloned from."""
    found = [ROOT]
    done = subprocess.run(["git", "-C", str(ROOT), "remote", "get-url", "origin"], capture_output=True, text=True)
    if done.returncode == 0 and Path(done.stdout.strip()).is_dir():
        found.append(Path(done.stdout.strip()).resolve())
    return found


# the shared data folder sits beside the main checkout; worktrees and clones live one or more levels further down
G1_SHARED = [p / "shared/data/lerobot_v21_unitree_g1" for c in _checkouts() for p in c.parents]
G1 = Path(os.environ.get("MIDLE_TEST_G1", next((p for p in G1_SHARED if (p / "meta/info.json").is_file()), G1_SHARED[0])))
needs_g1 = pytest.mark.skipif(not (G1 / "meta/info.json").is_file(),
                              reason="the G1 LeRobot v2.1 dataset is in no shared/data folder above the checkout (MIDLE_TEST_G1 names it)")
G1_MAPPING = """
[signals]
state = ["observation.state[kRightShoulderPitch]", "observation.state[kRightShoulderRoll]", "observation.state[kRightElbow]"]
command = ["action[kRightShoulderPitch]", "action[kRightShoulderRoll]", "action[kRightElbow]"]
"""


def ingest(cli, store: Path, *args: str, task: str = "robot-arm") -> dict:
    result = cli("ingest", *args, "--task", task, "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


@pytest.mark.parametrize(
    ("names", "flat", "problem"),
    [
        (["a", "b"], ["a", "b"], None),
        ([["a", "b"]], ["a", "b"], None),
        ({"motors": ["a", "b"]}, ["a", "b"], None),
        ({"arm": ["a"], "gripper": ["b"]}, ["a", "b"], None),
        (None, None, None),
        (["a"], ["a"], "features.f.names has 1 entries but shape is [2]"),
    ],
)
def test_names_in_every_shape_flatten_and_mismatches_are_reported(names, flat, problem) -> None:
    assert flat_names("f", {"shape": [2], "names": names}) == (flat, problem)


def test_each_frame_reads_back_its_task_text_as_lerobot_looks_it_up(cli, store, tmp_path) -> None:
    out = ingest(cli, store, str(EXAMPLE), "--mapping", str(ROOT / "data/examples/lerobot/mapping.toml"))
    folder = Path(out["artifact"]["path"])
    tasks = pd.read_parquet(folder / "meta/tasks.parquet")
    frames = pd.read_parquet(folder / "data/chunk-000/file-000.parquet")
    # LeRobot v3.0: item["task"] = meta.tasks.iloc[task_index].name, the index being the task text
    assert [tasks.iloc[int(i)].name for i in frames["task_index"]] == ["Trace the diamond."] * len(frames)
    assert list(pd.read_parquet(folder / "meta/episodes/chunk-000/file-000.parquet")["tasks"].map(list)) == [["Trace the diamond."]] * 2
    sim = cli("simulate", "--task", "robot-arm", "--episodes", "2", "--steps", "5", "--store", str(tmp_path / "s"), "--json")
    folder = Path(json.loads(sim.stdout)["artifact"]["path"])
    tasks = pd.read_parquet(folder / "meta/tasks.parquet")
    assert tasks.index.tolist() == ["robot-arm"] and tasks["task_index"].tolist() == [0]


def test_example_v21_dataset_with_default_keys(cli, store) -> None:
    out = ingest(cli, store, str(EXAMPLE), "--mapping", str(ROOT / "data/examples/lerobot/mapping.toml"))
    assert (out["episodes"], out["frames"], out["fps"], out["rows_in"]) == (2, 238, 20.0, 240)
    data = demos_io.read(Path(out["artifact"]["path"]))
    source = pq.read_table(EXAMPLE / "data/chunk-000/episode_000000.parquet").to_pandas()
    x = np.stack(source["observation.state"].to_numpy())
    assert np.allclose(data.frames["observation.state"][:119], x[:119]) and np.allclose(data.frames["observation.next_state"][:119], x[1:])
    assert np.allclose(data.frames["observation.goal"][:119], np.stack(source["observation.goal"].to_numpy())[:119])
    assert data.episodes["condition"] == ["Trace the diamond."] * 2 and data.episodes["source_task"] == ["Trace the diamond."] * 2
    raw = sorted(p.name for p in (Path(out["artifact"]["path"]) / "raw").iterdir())
    assert raw == ["000-data_chunk-000_episode_000000.parquet", "000-data_chunk-000_episode_000001.parquet", "000-files.parquet"]
    copied = Path(out["artifact"]["path"]) / "raw" / raw[0]
    assert copied.read_bytes() == (EXAMPLE / "data/chunk-000/episode_000000.parquet").read_bytes()


def test_v30_dataset_written_by_simulate_ingests_back_to_the_same_frames(cli, store, tmp_path) -> None:
    sim = cli("simulate", "--task", "robot-arm", "--episodes", "3", "--steps", "6", "--store", str(store), "--json")
    folder = Path(json.loads(sim.stdout)["artifact"]["path"])
    mapping = tmp_path / "map.toml"
    mapping.write_text('[signals]\nassist = "assist.action"\nexecuted = "action.executed"\ngoal = "observation.goal"\n')
    out = ingest(cli, tmp_path / "other", str(folder), "--mapping", str(mapping), "--format", "lerobot")
    assert out["episodes"] == 3 and out["frames"] == 15 and out["fps"] == 5.0  # 6 recorded states per episode -> 5 frames
    a, b = demos_io.read(folder), demos_io.read(Path(out["artifact"]["path"]))
    keep = a.frames["frame_index"] < 5
    for column in ("observation.state", "action", "assist.action", "action.executed", "observation.goal"):
        assert np.allclose(a.frames[column][keep], b.frames[column], atol=1e-6), column


def test_v20_dataset_with_flat_names_and_a_by_name_selection(cli, store, tmp_path) -> None:
    root = tmp_path / "v20"
    shutil.copytree(EXAMPLE, root)
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v2.0"
    info["features"]["observation.state"]["names"] = ["x", "y", "z"]
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/episodes_stats.jsonl").rename(root / "meta/stats.json")
    mapping = tmp_path / "map.toml"
    mapping.write_text('[signals]\nstate = ["observation.state[y]", "observation.state[x]", "observation.state[z]"]\n')
    out = ingest(cli, store, str(root), "--mapping", str(mapping))
    data = demos_io.read(Path(out["artifact"]["path"]))
    source = np.stack(pq.read_table(root / "data/chunk-000/episode_000000.parquet").to_pandas()["observation.state"].to_numpy())
    assert np.allclose(data.frames["observation.state"][0], source[0][[1, 0, 2]])


def test_names_that_do_not_fit_the_shape_warn_and_block_selection_by_name(cli, store, tmp_path) -> None:
    root = tmp_path / "bad_names"
    shutil.copytree(EXAMPLE, root)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["names"] = ["x", "y"]
    (root / "meta/info.json").write_text(json.dumps(info))
    out = ingest(cli, store, str(root))
    assert any("features.observation.state.names has 2 entries but shape is [3]" in w for w in out["warnings"])
    mapping = tmp_path / "map.toml"
    mapping.write_text('[signals]\nstate = ["observation.state[x]", "observation.state[y]", "observation.state[1]"]\n')
    result = cli("ingest", str(root), "--mapping", str(mapping), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "selects by name, but features.observation.state.names has 2 entries" in result.stderr


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda info: info.update(codebase_version="v1.6"), r"codebase_version 'v1.6' is not supported \(known: v2.0, v2.1, v3.0\)"),
        (lambda info: info.pop("codebase_version"), r"codebase_version None is not supported"),
    ],
)
def test_unknown_codebase_version_is_exit_3(cli, store, tmp_path, edit, message) -> None:
    root = tmp_path / "ds"
    shutil.copytree(EXAMPLE, root)
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))
    result = cli("ingest", str(root), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3
    import re

    assert re.search(message, result.stderr) and "meta/info.json" in result.stderr
    assert not (store / "demos").exists()


def test_mapping_key_absent_from_the_dataset_and_truncated_parquet(cli, store, tmp_path) -> None:
    mapping = tmp_path / "map.toml"
    mapping.write_text('[signals]\nstate = "observation.ee_pos"\n')
    result = cli("ingest", str(EXAMPLE), "--mapping", str(mapping), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "names 'observation.ee_pos', not a column of the data; columns: observation.state" in result.stderr
    root = tmp_path / "cut"
    shutil.copytree(EXAMPLE, root)
    data = root / "data/chunk-000/episode_000001.parquet"
    data.write_bytes(data.read_bytes()[:900])
    result = cli("ingest", str(root), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "episode_000001.parquet: not a readable Parquet file" in result.stderr
    assert not (store / "demos").exists()


def test_a_missing_episode_file_warns_and_a_missing_participant_column_names_the_file(cli, store, tmp_path) -> None:
    root = tmp_path / "part"
    shutil.copytree(EXAMPLE, root)
    (root / "data/chunk-000/episode_000001.parquet").unlink()
    out = ingest(cli, store, str(root))
    assert out["episodes"] == 1
    assert f"{root}: meta/info.json declares total_episodes 2, the data files hold 1; the dataset may be incomplete" in out["warnings"][0]
    mapping = tmp_path / "map.toml"
    mapping.write_text('[source]\nparticipant = "subject"\n')
    result = cli("ingest", str(root), "--mapping", str(mapping), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert "episode_000000.parquet: the mapping names 'subject' for a participant or condition, not a column" in result.stderr


@needs_g1
def test_real_g1_dataset_with_nested_names(cli, store, tmp_path) -> None:
    mapping = tmp_path / "g1.toml"
    mapping.write_text(G1_MAPPING)
    out = ingest(cli, store, str(G1), "--mapping", str(mapping))
    assert (out["episodes"], out["rows_in"], out["fps"], out["quarantine"]) == (100, 35965, 30.0, {})
    assert out["frames"] == 35965 - 100  # N recorded states give N - 1 transitions per episode
    info = json.loads((Path(out["artifact"]["path"]) / "meta/info.json").read_text())
    assert info["midle"]["ingest"]["source_fields"]["state"] == ["kRightShoulderPitch", "kRightShoulderRoll", "kRightElbow"]
    data = demos_io.read(Path(out["artifact"]["path"]))
    first = pq.read_table(G1 / "data/chunk-000/episode_000000.parquet").to_pandas()
    state = np.stack(first["observation.state"].to_numpy())
    assert data.episodes["length"][0] == len(first) - 1
    assert np.allclose(data.frames["observation.state"][: len(first) - 1], state[:-1][:, [7, 8, 10]], atol=1e-6)
    # joint angles (rad) given as the arm's end-effector position (m): the scale and the dynamics both say so
    assert any("the logged state's scale is not task robot-arm's (entry 2: 1.24 vs 0.2;" in w for w in out["warnings"]), out["warnings"]
    assert any("the logged dynamics are not task robot-arm's" in w for w in out["warnings"])
    tasks = pd.read_parquet(Path(out["artifact"]["path"]) / "meta/tasks.parquet")
    assert tasks.index.tolist() == ["Pick up the yellow bottle on the table."]


@pytest.mark.slow
@needs_g1
def test_g1_with_its_identified_task_file_ingests_without_a_wrong_task_warning(cli, store, tmp_path) -> None:
    mapping = tmp_path / "g1.toml"
    mapping.write_text(G1_MAPPING)
    ingest(cli, store, str(G1), "--mapping", str(mapping))
    result = cli("task", "identify", "--out", str(tmp_path / "g1-task.toml"), "--store", str(store))
    assert result.exit_code == 0, result.stderr
    again = cli("ingest", str(G1), "--mapping", str(mapping), "--task-file", str(tmp_path / "g1-task.toml"), "--store", str(store),
                "--json")
    assert again.exit_code == 0, again.stderr
    warnings = json.loads(again.stdout)["warnings"]
    assert not [w for w in warnings if "not task" in w], warnings
    for command in (("fit", "--epochs", "1", "--set", "fit.response_episodes=0"), ("predict",)):
        result = cli(*command, "--store", str(store), "--json")
        assert result.exit_code == 0, result.stderr
    report = cli("report", "--model", "latest", "--demos", "latest", "--format", "json", "--store", str(store), "--json")
    assert report.exit_code == 0, report.stderr
    people = json.loads(report.stdout)["participants"]
    assert len(people["episodes"]) == json.loads(again.stdout)["episodes"] and people["participants"]


def _set_fps(root: Path, fps: object) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    info["fps"] = fps
    (root / "meta/info.json").write_text(json.dumps(info))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda root: (root / "meta/tasks.jsonl").write_text('{"task_index": 0, "task": \n'),
         r"meta/tasks.jsonl: line 1 is not a task \(JSONDecodeError"),
        (lambda root: (root / "meta/tasks.jsonl").write_text('{"index": 0, "name": "x"}\n'),
         r"meta/tasks.jsonl: line 1 is not a task \(KeyError: 'task'\)"),
        (lambda root: _set_fps(root, "twenty"), r"meta/info.json: fps must be a positive number of frames per second, got 'twenty'"),
        (lambda root: _set_fps(root, -20), r"meta/info.json: fps must be a positive number of frames per second, got -20"),
    ],
)
def test_damaged_tasks_or_fps_metadata_is_one_line_exit_3(cli, store, tmp_path, edit, message) -> None:
    import re

    root = tmp_path / "ds"
    shutil.copytree(EXAMPLE, root)
    edit(root)
    result = cli("ingest", str(root), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and re.search(message, result.stderr), result.stderr
    assert not (store / "demos").exists()


def test_a_metadata_text_file_that_is_not_utf8_is_kept_without_text(cli, store, tmp_path) -> None:
    root = tmp_path / "ds"
    shutil.copytree(EXAMPLE, root)
    (root / "README.md").write_bytes(b"\xff\xfe notes in UTF-16")
    out = ingest(cli, store, str(root))
    files = pq.read_table(Path(out["artifact"]["path"]) / "raw/000-files.parquet").to_pydict()
    assert files["text"][files["path"].index("README.md")] is None
    assert files["text"][files["path"].index("meta/info.json")].startswith("{")


def _with_images(root: Path, bytes_per_row: int, rows: int) -> int:
    """Rewrite a copy of the example as one data file of ``rows`` rows plus an unmapped image column; its size in bytes."""
    shutil.copytree(EXAMPLE, root)
    source = pq.read_table(root / "data/chunk-000/episode_000000.parquet")
    (root / "data/chunk-000/episode_000001.parquet").unlink()
    table = source.take(np.arange(rows) % source.num_rows)
    import pyarrow as pa

    table = table.set_column(table.schema.get_field_index("timestamp"), "timestamp", pa.array(np.arange(rows) / 20.0, pa.float32()))
    table = table.set_column(table.schema.get_field_index("episode_index"), "episode_index", pa.array(np.arange(rows) // 1000))
    image = pa.array([np.random.default_rng(i).bytes(bytes_per_row) for i in range(rows)], pa.binary())
    pq.write_table(table.append_column("observation.image", image), root / "data/chunk-000/episode_000000.parquet", compression="none")
    return int(image.nbytes)


READ_PEAK = """
import json, sys, tracemalloc
from pathlib import Path
import pandas  # imported by pyarrow on first use: its own memory is not the read's
import pyarrow as pa
from midle_cli.ingest import lerobot
from midle_cli.ingest.mapping import load
from midle_cli.ingest.source import ReadContext
tracemalloc.start()
result = lerobot.read([Path(sys.argv[1])], "lerobot", load(None), ReadContext(3, 3, "", "", None))
print(json.dumps({"rows": sum(len(ep.clocks[0].time) for ep in result.episodes), "episodes": len(result.episodes),
                  "numpy_peak": tracemalloc.get_traced_memory()[1], "arrow_peak": pa.default_memory_pool().max_memory()}))
"""


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_the_reader_holds_the_mapped_columns_only_and_no_whole_file(tmp_path) -> None:
    import subprocess
    import sys

    root, rows = tmp_path / "ds", 20_000
    image_bytes = _with_images(root, 2_000, rows)
    # a fresh interpreter, so that Arrow's high-water mark (which tracemalloc does not see) is this read's alone
    out = subprocess.run([sys.executable, "-c", READ_PEAK, str(root)], capture_output=True, text=True, check=True).stdout
    got = json.loads(out)
    assert (got["rows"], got["episodes"]) == (rows, rows // 1000)
    mapped = rows * (3 + 3) * 8  # observation.state and action as float64
    # the unmapped 40 MB image column is never read: Arrow's peak is a batch of the mapped columns, numpy's a few copies of them
    assert got["arrow_peak"] < image_bytes / 10, (got, image_bytes)
    assert got["numpy_peak"] < 5 * mapped + 2_000_000, (got, mapped)


def test_episodes_are_grouped_as_a_plain_loop_groups_them_in_any_row_order() -> None:
    from midle_cli.ingest.lerobot import _groups

    keys = np.random.default_rng(0).integers(0, 7, 500)
    keys[:40] = 3  # a contiguous run, read as a slice
    expected = {str(k): np.flatnonzero(keys == k) for k in dict.fromkeys(keys.tolist())}
    got = _groups(keys)
    assert [k for k, _ in got] == list(expected)
    for key, rows in got:
        assert np.array_equal(np.arange(500)[rows], expected[key]), key
    assert _groups(np.zeros(5, dtype=np.int64)) == [("0", slice(0, 5))]


def test_a_dataset_over_the_row_limit_is_refused_from_its_footers_before_reading(cli, store, monkeypatch) -> None:
    from midle_cli.ingest import lerobot

    monkeypatch.setattr(lerobot, "_batches", lambda *a: pytest.fail("data read past the limit"))
    result = cli("ingest", str(EXAMPLE), "--task", "robot-arm", "--store", str(store), "--set", "ingest.max_rows=239")  # 240 rows
    assert result.exit_code == 3 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert (f"{EXAMPLE}: 240 rows in data/, more than ingest.max_rows = 239, the source rows one run reads"
            in result.stderr and "fix: ingest the logs in parts of at most 239 rows" in result.stderr)
    assert not store.exists()
