"""`midle ingest` as a whole: the example study's accounting, templates, format detection, settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from midle_cli.artifacts import demos as demos_io
from midle_cli.ingest import detect, mapping, templates

ROOT = Path(__file__).resolve().parents[1]
CSV = ROOT / "data/examples/csv"


def ingest(cli, store: Path, *args: str) -> dict:
    result = cli("ingest", *args, "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def test_example_study_quarantine_explains_every_row_count_difference(cli, store) -> None:
    out = ingest(cli, store, str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm", "--fps", "5")
    assert out["quarantine"] == {"time_duplicate": 12, "time_backwards": 1, "wrong_field_count": 1, "nan": 1, "missing": 1}
    assert (out["rows_in"], out["rows_used"], out["rows_dropped"]) == (814, 800, 14)
    folder = Path(out["artifact"]["path"])
    q = pq.read_table(folder / "meta/quarantine.parquet").to_pandas()
    assert (q.action == "dropped").sum() == out["rows_dropped"] and set(q[q.action == "filled"].reason) == {"nan", "missing"}
    raw = pq.read_table(folder / "raw/000-arm_study.parquet").to_pandas()
    assert len(raw) == out["rows_in"]
    used = raw.drop(index=q[q.action == "dropped"].raw_row)
    data = demos_io.read(folder)
    for e, trial in enumerate(data.episodes["source_episode"]):
        t = pd.to_numeric(used[used.trial == trial].timestamp_ms) / 1000.0
        assert data.episodes["length"][e] == int(np.floor((t.max() - t.min()) * 5 + 1e-3))  # the grid spans the used rows
    assert sum(data.episodes["length"]) == out["frames"] == 196 and out["rate_before_hz"] == pytest.approx(20, abs=0.1)
    assert data.episodes["participant"] == ["P01", "P01", "P02", "P02"] and set(data.episodes["condition"]) == {"bias-x"}
    x = data.frames["observation.state"]
    assert 0.3 < x[:, :2].min() + 0.5 and np.abs(x[:, 2] - 0.2).max() < 0.1  # millimetres became metres
    assert out["derived"] == ["action.executed"]
    assert np.allclose(data.frames["action.executed"], 0.5 * data.frames["assist.action"] + 0.5 * data.frames["action"], atol=1e-6)


def test_text_summary_names_counts_and_rates(cli, store) -> None:
    result = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm", "--fps", "5",
                 "--store", str(store))
    assert result.exit_code == 0
    assert "4 episodes from 4 source episodes, 196 frames, 39.2 s" in result.stdout
    assert "rows: 814 read, 800 used, 14 dropped; rate 20 Hz -> 5 Hz (--fps)" in result.stdout
    assert "quarantine: missing 1, nan 1, time_backwards 1, time_duplicate 12, wrong_field_count 1" in result.stdout
    again = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm", "--fps", "5",
                "--store", str(store))
    assert again.exit_code == 0 and "is up to date" in again.stdout


@pytest.mark.parametrize("fmt", sorted(templates.TEMPLATES))
def test_every_mapping_template_prints_and_parses(cli, tmp_path, fmt) -> None:
    result = cli("ingest", "--print-mapping-template", "--format", fmt)
    assert result.exit_code == 0 and f'format = "{fmt}"' in result.stdout
    path = tmp_path / "map.toml"
    path.write_text(result.stdout)
    parsed = mapping.load(path)
    assert parsed.format == fmt and parsed.refs("state") and parsed.refs("command")


def test_template_needs_a_format(cli) -> None:
    result = cli("ingest", "--print-mapping-template")
    assert result.exit_code == 2 and "--print-mapping-template needs --format csv|jsonl|lerobot|hdf5|rosbag|mcap" in result.stderr


def test_format_detection(tmp_path) -> None:
    assert detect([ROOT / "data/examples/lerobot/arm_v21"]) == "lerobot"
    assert detect([ROOT / "data/examples/rosbag/arm_ros2_sqlite3", ROOT / "data/examples/rosbag/arm_ros1.bag"]) == "rosbag"
    assert detect([CSV / "arm_study.csv"]) == "csv"
    with pytest.raises(Exception, match=r"the paths mix formats \(csv, hdf5\)"):
        detect([CSV / "arm_study.csv", ROOT / "data/examples/hdf5/robomimic_arm.hdf5"])
    with pytest.raises(Exception, match=r"cannot tell the format of .*log.dat from its name; fix: give --format"):
        detect([tmp_path / "log.dat"])


def test_usage_errors_for_paths_and_settings(cli, store, tmp_path) -> None:
    result = cli("ingest", "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "no input: give the logs to ingest" in result.stderr
    result = cli("ingest", str(tmp_path / "missing.csv"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "missing.csv does not exist" in result.stderr
    result = cli("ingest", str(CSV / "arm_study.csv"), "--task", "robot-arm", "--set", "ingest.on_gap=ignore", "--store", str(store))
    assert result.exit_code == 2 and "ingest.on_gap must be one of split, reject, got 'ignore'" in result.stderr
    result = cli("ingest", str(CSV / "arm_study.csv"), "--task", "robot-arm", "--fps", "-1", "--store", str(store))
    assert result.exit_code == 2 and "ingest.fps must be > 0" in result.stderr
    result = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm", "--fps", "5",
                 "--set", "task.dt=0.1", "--store", str(store))
    assert result.exit_code == 2 and "--fps 5.0 disagrees with task.dt = 0.1" in result.stderr
    (tmp_path / "f.toml").write_text('[source]\nformat = "csv"\n')
    result = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(tmp_path / "f.toml"), "--format", "jsonl", "--task", "robot-arm",
                 "--store", str(store))
    assert result.exit_code == 2 and "--format jsonl disagrees with the mapping's [source] format = 'csv'" in result.stderr
    dupes = tmp_path / "dupes.csv"
    dupes.write_text("t,x,x\n0,1,2\n")
    result = cli("ingest", str(dupes), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "column 'x' appears more than once in the header" in result.stderr
    assert not (store / "demos").exists()


def test_without_a_task_ingest_is_exit_2_listing_the_tasks(cli, store) -> None:
    result = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--store", str(store))
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert "ingest needs the task the logs demonstrate" in result.stderr
    assert "--task NAME, one of lunar-lander, robot-arm, goal-influence, preference-influence, or --task-file FILE" in result.stderr
    assert not (store / "demos").exists()


def test_task_dt_sets_the_grid_and_settings_come_from_the_environment(cli, store) -> None:
    out = ingest(cli, store, str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm",
                 "--set", "task.dt=0.5")
    assert out["fps"] == 2.0 and out["frames"] == 4 * 19 and out["fps_reason"] == "1/task.dt, task.dt = 0.5 s"
    result = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm",
                 "--store", str(store))
    assert "rate 20 Hz -> 20 Hz (the source's median rate; --fps 5 would match robot-arm's dt 0.2 s)" in result.stdout
    env = {"MIDLE_INGEST__MIN_FRAMES": "50"}
    result = cli("ingest", str(CSV / "arm_study.csv"), "--mapping", str(CSV / "mapping.toml"), "--task", "robot-arm", "--fps", "5",
                 "--store", str(store), env=env)
    assert result.exit_code == 3 and "too_short" in result.stderr  # every 49-frame episode is shorter than 50


def test_config_show_lists_the_ingest_settings(cli) -> None:
    result = cli("config", "show", "--stage", "ingest", "--json")
    values = json.loads(result.stdout)["ingest"]
    assert values["on_gap"] == "split" and values["time_order"] == "drop" and values["fps"] is None and values["alpha"] == 0.5
