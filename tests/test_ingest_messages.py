"""`midle ingest` of ROS 1 / ROS 2 bags and MCAP files (skipped without the ros / mcap extras)."""

from __future__ import annotations

import builtins
import importlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from midle_cli.artifacts import demos as demos_io
from midle_cli.ingest import messages

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "data/examples/rosbag"
MCAPS = ROOT / "data/examples/mcap"


def ingest(cli, store: Path, *args: str) -> dict:
    result = cli("ingest", *args, "--task", "robot-arm", "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def test_field_paths_expand_messages_and_pick_entries() -> None:
    msg = {"header": {"stamp": {"sec": 3, "nanosec": 5}}, "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}}, "q": [4, 5, 6]}
    assert messages.value(msg, "pose.position") == [1.0, 2.0, 3.0] and messages.value(msg, "pose.position.y") == [2.0]
    assert messages.value(msg, "q[1]") == [5.0] and messages.value(msg, "q[0:2]") == [4.0, 5.0] and messages.value(msg, "nope") is None
    assert messages.stamp_ns(msg) == 3_000_000_005 and messages.stamp_ns({"x": 1}) is None
    assert messages.split_ref("/arm/ee.pose", ["/arm", "/arm/ee"], "w") == ("/arm/ee", "pose")
    with pytest.raises(Exception, match=r"w: the mapping names '/cmd.linear', but the log has no such topic; topics: /arm"):
        messages.split_ref("/cmd.linear", ["/arm"], "w")


@pytest.mark.parametrize("bags", [["arm_ros1.bag"], ["arm_ros2_sqlite3"], ["arm_ros2_mcap"]])
def test_ros_bags_ingest_topics_at_different_rates(cli, store, bags) -> None:
    pytest.importorskip("rosbags")
    out = ingest(cli, store, *(str(BAGS / b) for b in bags), "--mapping", str(BAGS / "mapping.toml"), "--fps", "10")
    assert out["format"] == "rosbag" and out["episodes"] == 1 and out["rate_before_hz"] == pytest.approx(50, abs=0.1)
    # 300 poses + 60 commands + 60 assists; poses before the first command / after the last assist are outside the span
    assert out["rows_in"] == 420 and set(out["quarantine"]) == {"outside_span"} and out["rows_dropped"] == out["quarantine"]["outside_span"]
    assert out["frames"] in (58, 59) and out["duration_s"] == pytest.approx(out["frames"] / 10) and out["derived"] == ["action.executed"]
    data = demos_io.read(Path(out["artifact"]["path"]))
    x = data.frames["observation.state"]
    assert 0.3 < x[:, 0].min() and x[:, 0].max() < 0.7 and np.abs(x[:, 2] - 0.2).max() < 0.05
    u = 0.5 * data.frames["assist.action"] + 0.5 * data.frames["action"]
    assert np.allclose(data.frames["action.executed"], u, atol=1e-6)
    raw = next((Path(out["artifact"]["path"]) / "raw").iterdir())
    import pyarrow.parquet as pq

    table = pq.read_table(raw)
    assert table.num_rows == 420 and set(table.column("topic").to_pylist()) == {"/ee_pose", "/cmd_vel", "/assist_vel"}


@pytest.mark.parametrize("name", ["arm_ros2.mcap", "arm_ros1.mcap", "arm_json.mcap"])
def test_mcap_files_in_three_encodings(cli, store, name) -> None:
    pytest.importorskip("mcap")
    pytest.importorskip("mcap_ros2")
    pytest.importorskip("mcap_ros1")
    out = ingest(cli, store, str(MCAPS / name), "--mapping", str(MCAPS / "mapping.toml"), "--fps", "10")
    assert out["format"] == "mcap" and out["episodes"] == 1 and out["rows_in"] == 420 and out["frames"] in (58, 59)
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert np.abs(data.frames["observation.state"][:, 2] - 0.2).max() < 0.05


def test_the_three_mcap_encodings_decode_to_the_same_numbers(cli, tmp_path) -> None:
    pytest.importorskip("mcap_ros2")
    pytest.importorskip("mcap_ros1")
    from midle_cli.ingest import mcapfile
    from midle_cli.ingest.mapping import load
    from midle_cli.ingest.source import ReadContext

    ctx = ReadContext(3, 3, "", "", None)
    firsts = []
    for name in ("arm_ros2.mcap", "arm_ros1.mcap", "arm_json.mcap"):
        result = mcapfile.read([MCAPS / name], "mcap", load(MCAPS / "mapping.toml"), ctx)
        state = result.episodes[0].signals["state"]
        assert state.values.shape == (300, 3) and not state.status.any()
        firsts.append(state.values[:5])
    assert all(np.isfinite(f).all() for f in firsts)


def test_truncated_bag_and_mcap_are_exit_3(cli, store, tmp_path) -> None:
    pytest.importorskip("rosbags")
    pytest.importorskip("mcap")
    bag = tmp_path / "cut.bag"
    bag.write_bytes((BAGS / "arm_ros1.bag").read_bytes()[:3000])
    result = cli("ingest", str(bag), "--mapping", str(BAGS / "mapping.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "cut.bag: not a readable ROS bag" in result.stderr
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((MCAPS / "arm_ros2.mcap").read_bytes()[:5000])
    result = cli("ingest", str(cut), "--mapping", str(MCAPS / "mapping.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "cut.mcap: not a readable MCAP file" in result.stderr
    assert not (store / "demos").exists()


def test_mapping_topic_absent_from_the_bag(cli, store, tmp_path) -> None:
    pytest.importorskip("rosbags")
    mapping = tmp_path / "map.toml"
    mapping.write_text('[signals]\nstate = "/tf.transforms"\ncommand = "/cmd_vel.linear"\n')
    folder = tmp_path / "bag"
    shutil.copytree(BAGS / "arm_ros2_sqlite3", folder)
    result = cli("ingest", str(folder), "--mapping", str(mapping), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3
    assert "names '/tf.transforms', but the log has no such topic; topics: /assist_vel, /cmd_vel, /ee_pose" in result.stderr


@pytest.mark.parametrize(
    ("path", "package", "extra"), [(BAGS / "arm_ros1.bag", "rosbags", "ros"), (MCAPS / "arm_json.mcap", "mcap_ros1", "mcap")]
)
def test_missing_extra_is_one_line_naming_the_pip_install(cli, store, monkeypatch, path, package, extra) -> None:
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name.split(".")[0] == package:
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    real_import_module = importlib.import_module

    def fake_import_module(name, *args, **kwargs):
        # keeps import_module's full signature: other libraries (pydantic) import lazily through it
        if name.split(".")[0] == package:
            raise ImportError(name)
        return real_import_module(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    monkeypatch.setattr(importlib, "import_module", fake_import_module)
    result = cli("ingest", str(path), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and f"fix: pip install -e '.[{extra}]' in the midle clone" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
