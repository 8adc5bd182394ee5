"""`midle ingest --format hdf5`: robomimic files, raw robosuite recordings with kinematic replay, bad files.

Real human teleoperation recordings are not in the repository; point MIDLE_TEST_ROBOSUITE at a
folder with a robosuite ``demo.hdf5`` (and its ``models/``) to check one, e.g. robosuite 0.1's
SawyerLift demonstrations.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import script

from midle_cli.artifacts import demos as demos_io
from midle_cli.ingest import replay

h5py = pytest.importorskip("h5py")

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data/examples/hdf5"
REAL = os.environ.get("MIDLE_TEST_ROBOSUITE")


def examples_module():
    return script(ROOT / "data/examples/make_examples.py")


def ingest(cli, store: Path, *args: str) -> dict:
    result = cli("ingest", *args, "--task", "robot-arm", "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def test_robomimic_layout_with_a_few_lines_of_mapping(cli, store) -> None:
    out = ingest(cli, store, str(EXAMPLES / "robomimic_arm.hdf5"), "--mapping", str(EXAMPLES / "robomimic.toml"))
    assert (out["episodes"], out["frames"], out["fps"], out["quarantine"]) == (3, 3 * 119, 20.0, {})  # control_freq from env_args
    data = demos_io.read(Path(out["artifact"]["path"]))
    with h5py.File(EXAMPLES / "robomimic_arm.hdf5") as f:
        ee, actions = f["data/demo_1/obs/robot0_eef_pos"][()], f["data/demo_1/actions"][()]
    rows = slice(119, 238)
    assert np.allclose(data.frames["observation.state"][rows], ee[:-1], atol=1e-6)
    assert np.allclose(data.frames["action"][rows], actions[:-1, :3], atol=1e-6)
    assert data.episodes["source_episode"] == ["demo_0", "demo_1", "demo_2"]


def test_raw_robosuite_states_are_replayed_to_the_site_positions_of_closed_form_kinematics(cli, store) -> None:
    out = ingest(cli, store, str(EXAMPLES / "robosuite_arm/demo.hdf5"), "--mapping", str(EXAMPLES / "robosuite.toml"))
    assert (out["episodes"], out["frames"]) == (2, 2 * 99)
    data = demos_io.read(Path(out["artifact"]["path"]))
    with h5py.File(EXAMPLES / "robosuite_arm/demo.hdf5") as f:
        q = f["data/demo_1/states"][()][:, 1:4]
    expect = examples_module().arm_fk(q)
    assert np.abs(data.frames["observation.state"][:99] - expect[:-1]).max() < 1e-5
    v = (data.frames["observation.next_state"] - data.frames["observation.state"]) * data.fps
    corr = [np.corrcoef(v[:, a], data.frames["action"][:, a])[0, 1] for a in range(3)]
    assert min(corr) > 0.99, corr
    raw = Path(out["artifact"]["path"]) / "raw"
    assert sorted(p.name for p in raw.iterdir()) == ["000-demo-attrs.parquet", "000-demo.parquet"]


def test_strip_model_keeps_body_frames_and_repairs_list_attributes() -> None:
    xml = examples_module().ARM_XML
    stripped = replay.strip_model(xml, None, "test")
    assert "link1.stl" not in stripped and "wood.png" not in stripped and 'pos="0.3 0 0"' in stripped
    m = replay.model(xml, None, "test")
    q = np.array([[0.3, 0.5, 0.7], [-0.2, 0.1, 1.2]])
    states = np.concatenate([np.zeros((2, 1)), q, np.zeros((2, 3))], 1)
    assert np.allclose(replay.site_positions(m, states, "ee_site", "test"), examples_module().arm_fk(q), atol=1e-9)
    with pytest.raises(Exception, match=r"test: the model has no site 'hand'; its sites: ee_site"):
        replay.site_positions(m, states, "hand", "test")
    with pytest.raises(Exception, match=r"states has 5 columns, but the model needs 1 \+ nq \+ nv = 7"):
        replay.site_positions(m, states[:, :5], "ee_site", "test")


def test_assets_folder_restores_meshes_by_path_tail(tmp_path) -> None:
    meshes = tmp_path / "assets/robots/toy/meshes"
    meshes.mkdir(parents=True)
    stl = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\n" \
          "facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 0 1 0\nvertex 0 0 1\nendloop\nendfacet\nendsolid t\n"
    for name in ("link1.stl", "link2.stl"):
        (meshes / name).write_text(stl)
    stripped = replay.strip_model(examples_module().ARM_XML, tmp_path / "assets", "test")
    assert str((meshes / "link1.stl").resolve()) in stripped and "wood.png" not in stripped


def test_missing_site_and_missing_dataset_name_what_exists(cli, store, tmp_path) -> None:
    mapping = tmp_path / "map.toml"
    mapping.write_text('[signals]\nstate = "site:gripper0_grip_site"\ncommand = "actions[0:3]"\n')
    demo = str(EXAMPLES / "robosuite_arm/demo.hdf5")
    result = cli("ingest", demo, "--mapping", str(mapping), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "the model has no site 'gripper0_grip_site'; its sites: ee_site" in result.stderr
    result = cli("ingest", demo, "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "the end-effector position is not stored: map state = 'site:NAME'" in result.stderr
    assert "(sites: ee_site)" in result.stderr
    assert not (store / "demos").exists()


def test_truncated_and_non_hdf5_files_are_exit_3(cli, store, tmp_path) -> None:
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes((EXAMPLES / "robomimic_arm.hdf5").read_bytes()[:20_000])
    result = cli("ingest", str(cut), "--mapping", str(EXAMPLES / "robomimic.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and re.search(r"cut.hdf5: (not a readable HDF5 file|.*truncated or damaged)", result.stderr)
    empty = tmp_path / "empty.hdf5"
    empty.write_bytes(b"")
    result = cli("ingest", str(empty), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "empty.hdf5: not a readable HDF5 file" in result.stderr
    with h5py.File(tmp_path / "nodemo.hdf5", "w") as f:
        f["x"] = np.zeros(3)
    result = cli("ingest", str(tmp_path / "nodemo.hdf5"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3 and "no data/demo_N groups" in result.stderr
    assert not (store / "demos").exists()



def test_a_mapped_dataset_of_text_is_exit_3_naming_it(cli, store, tmp_path) -> None:
    path = tmp_path / "text.hdf5"
    with h5py.File(path, "w") as f:
        f["data/demo_0/obs/robot0_eef_pos"] = np.array([b"a"] * 10)
        f["data/demo_0/actions"] = np.zeros((10, 7))
    result = cli("ingest", str(path), "--mapping", str(EXAMPLES / "robomimic.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert "dataset obs/robot0_eef_pos of demo_0 is not numeric" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (store / "demos").exists()

def test_datasets_of_different_lengths_without_a_time_of_their_own_are_exit_3(cli, store, tmp_path) -> None:
    path = tmp_path / "uneven.hdf5"
    with h5py.File(path, "w") as f:
        f["data/demo_0/obs/robot0_eef_pos"] = np.cumsum(np.full((10, 3), 0.01), 0)
        f["data/demo_0/actions"] = np.zeros((6, 7))
        f["data"].attrs["env_args"] = json.dumps({"env_kwargs": {"control_freq": 5}})
    result = cli("ingest", str(path), "--mapping", str(EXAMPLES / "robomimic.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert "demo_0: the signals without a time of their own differ in length (state obs/robot0_eef_pos 10, command actions 6)" \
        in result.stderr and "[time] state = \"DATASET\"" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (store / "demos").exists()


@pytest.mark.parametrize("freq", ["fast", -20, 0])
def test_a_control_freq_that_is_not_a_positive_number_is_exit_3(cli, store, tmp_path, freq) -> None:
    path = tmp_path / "freq.hdf5"
    with h5py.File(path, "w") as f:
        f["data/demo_0/obs/robot0_eef_pos"] = np.zeros((10, 3))
        f["data/demo_0/actions"] = np.zeros((10, 7))
        f["data"].attrs["env_args"] = json.dumps({"env_kwargs": {"control_freq": freq}})
    result = cli("ingest", str(path), "--mapping", str(EXAMPLES / "robomimic.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert "env_args control_freq must be a positive number of Hz" in result.stderr and "[source] rate = 20" in result.stderr
    assert not (store / "demos").exists()


def test_model_file_by_name_is_found_in_the_models_folder(cli, store, tmp_path) -> None:
    folder = tmp_path / "rec"
    shutil.copytree(EXAMPLES / "robosuite_arm", folder)
    (folder / "models").mkdir()
    (folder / "models/model_1.xml").write_text(examples_module().ARM_XML)
    with h5py.File(folder / "demo.hdf5", "r+") as f:
        for demo in f["data"]:
            f["data"][demo].attrs["model_file"] = "model_1.xml"
    out = ingest(cli, store, str(folder / "demo.hdf5"), "--mapping", str(EXAMPLES / "robosuite.toml"))
    assert out["episodes"] == 2 and out["frames"] == 198


@pytest.mark.external
@pytest.mark.skipif(not REAL, reason="set MIDLE_TEST_ROBOSUITE to a folder with a real robosuite demo.hdf5 and models/")
def test_real_robosuite_teleoperation_recording(cli, store, tmp_path) -> None:
    path = Path(REAL) / "demo.hdf5"
    with h5py.File(path) as f:
        demos = list(f["data"])
        lengths = [len(f["data"][d]["states"]) for d in demos]
        site = "grip_site" if "right_dpos" in f["data"][demos[0]] else "robot0_ee"
        command = "right_dpos" if "right_dpos" in f["data"][demos[0]] else "actions[0:3]"
    mapping = tmp_path / "map.toml"
    mapping.write_text(f'[source]\ntime = "states[0]"\n[signals]\nstate = "site:{site}"\ncommand = "{command}"\n'
                       '[resample]\ncommand = "sum"\n')
    out = ingest(cli, store, str(path), "--mapping", str(mapping), "--fps", "10")
    assert out["episodes"] == len(demos) and out["rows_in"] == sum(lengths) and out["rows_dropped"] == 0
    data = demos_io.read(Path(out["artifact"]["path"]))
    x, x_next = data.frames["observation.state"], data.frames["observation.next_state"]
    assert 0.3 < np.abs(x).max() < 2.0  # metres, within an arm's reach
    assert np.linalg.norm(x_next - x, axis=1).max() < 0.05  # smooth: under 5 cm per 0.1 s frame
    v = (x_next - x) * data.fps
    u = data.frames["action"]
    lagged = [np.corrcoef(u[:-2, a], v[2:, a])[0, 1] for a in range(2)]
    assert min(lagged) > 0.4, lagged


# A two-operator recording in the robosuite layout: states and each arm's end effector at the control rate with their
# own epoch times, each operator's raw command stream (user_info/N/dpos) at its own rate with its own timestamps.
STATE_HZ, COMMAND_HZ, LAG_S, T0 = 20.0, 43.0, 0.137, 1_700_000_000.0
STREAMS_MAP = """[source]
time = "time"
time_unit = "epoch_s"
participants = { 0 = "p01", 1 = "p02" }
[signals]
state = "obs/robot{operator}_eef_pos"
command = "user_info/{operator}/dpos"
goal = [0.5, 0.0, 0.2]
[time]
command = "user_info/{operator}/timestamp"
"""


def command_at(t: np.ndarray, operator: int) -> np.ndarray:
    """The synthetic operator's command at times t (s since the stream began): distinct per operator and axis."""
    return np.stack([np.sin(1.3 * t + operator + a) for a in range(3)], axis=1)


def write_streams(path: Path, demos: int = 3) -> None:
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": "TwoArmHandover", "env_kwargs": {"control_freq": STATE_HZ}})
        for d in range(demos):
            g = f.create_group(f"data/demo_{d + 1}")
            steps = 40 + 7 * d
            t_state = T0 + 100 * d + np.arange(steps) / STATE_HZ
            g["time"] = t_state
            g["states"] = np.zeros((steps, 5))
            g["actions"] = np.zeros((steps, 14))
            for op in range(2):
                g[f"obs/robot{op}_eef_pos"] = np.cumsum(np.full((steps, 3), 0.001 * (op + 1)), 0)
                n_cmd = int((steps / STATE_HZ - LAG_S) * COMMAND_HZ)
                t_cmd = np.arange(n_cmd) / COMMAND_HZ
                g[f"user_info/{op}/timestamp"] = t_state[0] + LAG_S + t_cmd
                g[f"user_info/{op}/dpos"] = command_at(t_cmd, op)
            # float32 in the first demos, float64 in the last: the raw archive must keep both exactly
            dtype = np.float64 if d == demos - 1 else np.float32
            g["teleop_controls/arm0/rotation"] = (np.arange(steps * 4).reshape(steps, 4) / 7.0).astype(dtype)


def test_a_command_stream_with_its_own_timestamps_is_aligned_by_time_not_by_row(cli, store, tmp_path) -> None:
    path = tmp_path / "handover.hdf5"
    write_streams(path)
    (tmp_path / "map.toml").write_text(STREAMS_MAP)
    out = ingest(cli, store, str(path), "--mapping", str(tmp_path / "map.toml"), "--fps", "10")
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert data.episodes["participant"] == ["p01"] * 3 + ["p02"] * 3 and data.episodes["operator"] == ["0"] * 3 + ["1"] * 3
    for e in range(6):
        op, a, k = e // 3, data.episodes["dataset_from_index"][e], data.episodes["length"][e]
        # the grid starts where both streams have begun: the command's first sample, LAG_S after the first state
        start = data.episodes["source_start_s"][e]
        assert abs(start - LAG_S) < 1e-6  # epoch seconds in float64: sub-microsecond round-off
        expect = []
        for j in range(k):  # zero-order hold: the command's last sample at or before each grid time, by a plain loop
            t = start + j / 10.0 - LAG_S
            i = max(i for i in range(int(t * COMMAND_HZ) + 3) if i / COMMAND_HZ <= t + 1e-9)
            expect.append(command_at(np.array([i / COMMAND_HZ]), op)[0])
        assert np.allclose(data.frames["action"][a : a + k], np.array(expect), atol=1e-6)
        steps = 40 + 7 * (e % 3)
        ee = np.cumsum(np.full((steps, 3), 0.001 * (op + 1)), 0)
        grid = start + np.arange(k) / 10.0
        assert np.allclose(data.frames["observation.state"][a : a + k], np.interp(grid, np.arange(steps) / STATE_HZ, ee[:, 0])[:, None],
                           atol=1e-6)


def test_datasets_whose_dtype_differs_between_demos_are_archived_exactly(cli, store, tmp_path) -> None:
    import pyarrow.parquet as pq

    path = tmp_path / "handover.hdf5"
    write_streams(path)
    (tmp_path / "map.toml").write_text(STREAMS_MAP)
    out = ingest(cli, store, str(path), "--mapping", str(tmp_path / "map.toml"), "--fps", "10")
    raw = Path(out["artifact"]["path"]) / "raw"
    table = pq.read_table(raw / "000-handover.parquet")
    dtypes = pq.read_table(raw / "000-handover-dtypes.parquet").to_pylist()
    assert [(r["demo"], r["dataset"], r["dtype"]) for r in dtypes] == [
        ("demo_1", "teleop_controls/arm0/rotation", "float32"), ("demo_2", "teleop_controls/arm0/rotation", "float32"),
        ("demo_3", "teleop_controls/arm0/rotation", "float64")]
    with h5py.File(path) as f:
        for demo in ("demo_1", "demo_3"):
            rows = [i for i, d in enumerate(table.column("demo").to_pylist()) if d == demo]
            cells = table.column("teleop_controls/arm0/rotation").take(rows).to_pylist()
            got = np.array([c for c in cells if c is not None])  # a demo's rows run to its longest dataset (the commands)
            stored = f[f"data/{demo}/teleop_controls/arm0/rotation"][()]
            assert np.array_equal(got.astype(stored.dtype), stored) and np.array_equal(got, stored.astype(np.float64))


def test_a_mixed_string_and_number_dataset_gets_one_column_per_kind(cli, store, tmp_path) -> None:
    import pyarrow.parquet as pq

    path = tmp_path / "mixed.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_kwargs": {"control_freq": 5}})
        for d in range(2):
            f[f"data/demo_{d}/obs/robot0_eef_pos"] = np.cumsum(np.full((10, 3), 0.01), 0)
            f[f"data/demo_{d}/actions"] = np.zeros((10, 7))
            f[f"data/demo_{d}/note"] = np.array([b"a"] * 10) if d == 0 else np.arange(10.0)
    out = ingest(cli, store, str(path), "--mapping", str(EXAMPLES / "robomimic.toml"))
    table = pq.read_table(Path(out["artifact"]["path"]) / "raw/000-mixed.parquet")
    assert table.column("note@|S1()").to_pylist()[:10] == [b"a"] * 10
    assert table.column("note@float64()").to_pylist()[10:] == list(np.arange(10.0))


def test_participants_without_an_operator_placeholder_and_time_outside_hdf5_are_exit_2(cli, store, tmp_path) -> None:
    path = tmp_path / "handover.hdf5"
    write_streams(path, demos=1)
    (tmp_path / "map.toml").write_text(STREAMS_MAP.replace("{operator}", "0"))
    result = cli("ingest", str(path), "--mapping", str(tmp_path / "map.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "[source] participants names operators, but no reference holds {operator}" in result.stderr
    (tmp_path / "csv.toml").write_text('[signals]\nstate = ["x", "y", "z"]\ncommand = ["u", "v", "w"]\n[time]\ncommand = "t2"\n')
    (tmp_path / "log.csv").write_text("time,x,y,z,u,v,w,t2\n0,0,0,0,0,0,0,0\n")
    result = cli("ingest", str(tmp_path / "log.csv"), "--mapping", str(tmp_path / "csv.toml"), "--task", "robot-arm",
                 "--store", str(store))
    assert result.exit_code == 2 and "[time] command gives a signal its own time, which the hdf5 format reads" in result.stderr


def write_driven_streams(path: Path, demos: int = 4) -> None:
    """Two operators whose arms move by their own commands (held between samples), float32 and float64 demos mixed."""
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": "TwoArmHandover", "env_kwargs": {"control_freq": STATE_HZ}})
        for d in range(demos):
            g = f.create_group(f"data/demo_{d + 1}")
            steps = 60 + 5 * d
            t_state = T0 + 100 * d + np.arange(steps) / STATE_HZ
            g["time"] = t_state
            dtype = np.float64 if d % 2 else np.float32
            for op in range(2):
                n_cmd = int((steps / STATE_HZ - LAG_S) * COMMAND_HZ)
                t_cmd = LAG_S + np.arange(n_cmd) / COMMAND_HZ
                u = 0.3 * np.stack([np.sin(0.9 * t_cmd * (a + 1) + op + d) for a in range(3)], axis=1)
                held = u[np.clip(np.searchsorted(t_cmd, t_state - T0 - 100 * d, side="right") - 1, 0, n_cmd - 1)]
                ee = np.array([0.5, 0.1 * op, 0.2]) + np.concatenate([np.zeros((1, 3)), np.cumsum(0.4 / STATE_HZ * held, 0)[:-1]])
                g[f"obs/robot{op}_eef_pos"] = ee.astype(dtype)
                g[f"user_info/{op}/timestamp"] = t_state[0] + t_cmd
                g[f"user_info/{op}/dpos"] = u.astype(dtype)


@pytest.mark.slow
def test_a_two_operator_recording_goes_ingest_identify_fit_predict_report_with_its_own_task_file(cli, store, tmp_path) -> None:
    path = tmp_path / "handover.hdf5"
    write_driven_streams(path)
    mapping = tmp_path / "map.toml"
    mapping.write_text(STREAMS_MAP)
    s = ("--store", str(store))
    ingest(cli, store, str(path), "--mapping", str(mapping), "--fps", "10")
    found = cli("task", "identify", "--out", str(tmp_path / "handover.toml"), *s, "--json")
    assert found.exit_code == 0, found.stderr
    B = np.array(json.loads(found.stdout)["B"])
    assert np.allclose(np.diag(B), 0.4 / 10, rtol=0.2), B  # 0.4 m/s per unit command, on the 10 Hz grid
    own = cli("ingest", str(path), "--mapping", str(mapping), "--task-file", str(tmp_path / "handover.toml"), *s, "--json")
    assert own.exit_code == 0, own.stderr
    assert json.loads(own.stdout)["fps_reason"] == "1/task.dt, task.dt = 0.1 s"
    for command in (("fit", "--epochs", "2"), ("predict",)):
        result = cli(*command, *s, "--json")
        assert result.exit_code == 0, result.stderr
    report = cli("report", "--model", "latest", "--demos", "latest", "--format", "json", *s, "--json")
    assert report.exit_code == 0, report.stderr
    people = json.loads(report.stdout)["participants"]
    assert people["participants"] == ["p01", "p02"] and len(people["episodes"]) == 8


@pytest.mark.slow
def test_a_lift_like_robosuite_recording_goes_ingest_identify_fit_predict_report_with_its_own_task_file(cli, store, tmp_path) -> None:
    # the bundled raw robosuite file: states and actions only, the end effector replayed through its model_file
    path, mapping, s = str(EXAMPLES / "robosuite_arm/demo.hdf5"), str(EXAMPLES / "robosuite.toml"), ("--store", str(store))
    ingest(cli, store, path, "--mapping", mapping)
    found = cli("task", "identify", "--out", str(tmp_path / "lift.toml"), *s, "--json")
    assert found.exit_code == 0, found.stderr
    out = json.loads(found.stdout)
    v_per_command = np.diag(np.array(out["B"])) * 20.0  # the grid is the source's 20 Hz
    assert np.all(v_per_command > 0) and max(out["r2"]) > 0.9, out
    own = cli("ingest", path, "--mapping", mapping, "--task-file", str(tmp_path / "lift.toml"), *s, "--json")
    assert own.exit_code == 0, own.stderr
    own_out = json.loads(own.stdout)
    assert own_out["fps_reason"] == "1/task.dt, task.dt = 0.05 s" and not [w for w in own_out["warnings"] if "not task" in w]
    for command in (("fit", "--epochs", "2", "--set", "fit.response_episodes=0"), ("predict",)):
        result = cli(*command, *s, "--json")
        assert result.exit_code == 0, result.stderr
    report = cli("report", "--model", "latest", "--demos", "latest", *s, "--json")
    assert report.exit_code == 0, report.stderr
    people = json.loads(report.stdout)["participants"]
    assert len(people["episodes"]) == 2 and len(people["episodes"][0]["theta_hat_first"]) == len(people["theta_names"])
    assert any(f["file"] == "figures/participants_theta.png" for f in json.loads(report.stdout)["figures"])
