"""`ingest.max_rows`: every reader counts its source rows before parsing them and refuses more than the limit (exit 3)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from midle_cli.ingest import source

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data/examples"


def refused(cli, store: Path, limit: int, *args: str) -> str:
    """Ingest under ``ingest.max_rows = limit``: exit 3, one line on stderr, no store made; returns that line."""
    result = cli("ingest", *args, "--task", "robot-arm", "--store", str(store), "--set", f"ingest.max_rows={limit}")
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 3 and len(lines) == 1, result.stderr
    assert not store.exists()
    return lines[0]


def message(where: str, count: str, what: str, limit: int) -> str:
    return (f"{where}: {count} {what}, more than ingest.max_rows = {limit}, the source rows one run reads; "
            f"fix: ingest the logs in parts of at most {limit} rows, or --set ingest.max_rows=N")


def test_a_lerobot_dataset_one_row_over_the_limit_is_refused_from_its_footers(cli, store, monkeypatch) -> None:
    from midle_cli.ingest import lerobot

    monkeypatch.setattr(lerobot, "_batches", lambda *a: pytest.fail("data read past the limit"))
    dataset = EXAMPLES / "lerobot/arm_v21"  # 2 episodes of 120 rows
    assert message(str(dataset), "240", "rows in data/", 239) in refused(cli, store, 239, str(dataset))


def test_csv_and_jsonl_logs_over_the_limit_are_refused_by_their_line_count(cli, store, monkeypatch) -> None:
    from midle_cli.ingest import tabular

    monkeypatch.setattr(tabular, "read_csv", lambda *a: pytest.fail("parsed past the limit"))
    monkeypatch.setattr(tabular, "read_jsonl", lambda *a: pytest.fail("parsed past the limit"))
    for log, mapping in (("csv/arm_study.csv", "csv/mapping.toml"), ("jsonl/arm_session.jsonl", "jsonl/mapping.toml")):
        path = EXAMPLES / log
        lines = len(path.read_bytes().splitlines())
        assert message(str(path), str(lines), "lines", lines - 1) in refused(cli, store, lines - 1, str(path), "--mapping",
                                                                             str(EXAMPLES / mapping))


def test_an_hdf5_recording_over_the_limit_is_refused_from_its_dataset_shapes(cli, store, monkeypatch) -> None:
    h5py = pytest.importorskip("h5py")
    from midle_cli.ingest import hdf5

    path = EXAMPLES / "hdf5/robomimic_arm.hdf5"
    with h5py.File(path) as f:  # each demo's rows: its longest dataset
        steps = sum(max(ds.shape[0] for ds in hdf5._datasets(f["data"][d]).values() if ds.shape) for d in f["data"])
    assert steps == 3 * 120
    monkeypatch.setattr(hdf5, "_raw_tables", lambda *a: pytest.fail("datasets read past the limit"))
    line = refused(cli, store, steps - 1, str(path), "--mapping", str(EXAMPLES / "hdf5/robomimic.toml"))
    assert message(str(path), str(steps), "steps in data/demo_*", steps - 1) in line


@pytest.mark.parametrize("log", ["rosbag/arm_ros1.bag", "rosbag/arm_ros2_sqlite3", "mcap/arm_ros2.mcap"])
def test_bags_and_mcap_over_the_limit_are_refused_from_their_index_before_a_message_is_read(cli, store, monkeypatch, log) -> None:
    pytest.importorskip("rosbags" if log.startswith("rosbag") else "mcap_ros2")
    from midle_cli.ingest import mcapfile, rosbag

    module, reader = (rosbag, "_read_bag") if log.startswith("rosbag") else (mcapfile, "_read_file")
    monkeypatch.setattr(module, reader, lambda *a: pytest.fail("messages read past the limit"))
    path = EXAMPLES / log
    mapping = str(path.parent / "mapping.toml")
    assert message(str(path), "420", "messages", 419) in refused(cli, store, 419, str(path), "--mapping", mapping, "--fps", "10")


@pytest.mark.parametrize("log", ["rosbag/arm_ros1.bag", "mcap/arm_ros2.mcap"])
def test_a_log_whose_index_undercounts_is_stopped_while_read_at_the_limit(cli, store, monkeypatch, log) -> None:
    pytest.importorskip("rosbags" if log.startswith("rosbag") else "mcap_ros2")
    from midle_cli.ingest import mcapfile, rosbag

    monkeypatch.setattr(rosbag if log.startswith("rosbag") else mcapfile, "_count", lambda path: 0)  # an index that lies
    path = EXAMPLES / log
    line = refused(cli, store, 100, str(path), "--mapping", str(path.parent / "mapping.toml"), "--fps", "10")
    assert f"{path}: at least 101 messages (counted while reading: " in line
    assert "more than ingest.max_rows = 100, the source rows one run reads; fix: ingest the logs in parts of at most 100" in line


def test_the_limit_leaves_the_id_alone_and_must_be_positive(cli, store) -> None:
    log, mapping = str(EXAMPLES / "csv/arm_study.csv"), str(EXAMPLES / "csv/mapping.toml")
    args = ("ingest", log, "--mapping", mapping, "--task", "robot-arm", "--fps", "5", "--store", str(store), "--json")
    first = json.loads(cli(*args).stdout)
    again = cli(*args, "--set", "ingest.max_rows=1000000")
    assert again.exit_code == 0 and json.loads(again.stdout)["up_to_date"]
    assert json.loads(again.stdout)["artifact"]["id"] == first["artifact"]["id"]
    bad = cli(*args, "--set", "ingest.max_rows=0")
    assert bad.exit_code == 2 and "ingest.max_rows must be >= 1, got 0; fix: --set ingest.max_rows=10000000" in bad.stderr


def test_the_default_limit_is_ten_million_rows() -> None:
    from midle_cli.config import IngestConfig

    assert IngestConfig().max_rows == source.MAX_ROWS == 10_000_000
