"""`midle ingest --format hdf5`: robomimic files, raw robosuite recordings with kinematic replay, bad files.

Real human teleoperation recordings are not in the repository; point MIDLE_TEST_ROBOSUITE at a
folder with a robosuite ``demo.hdf5`` (and its ``models/``) to check one, e.g. robosuite 0.1's
SawyerLift demonstrations.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from midle_cli.artifacts import demos as demos_io
from midle_cli.ingest import replay

h5py = pytest.importorskip("h5py")

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data/examples/hdf5"
REAL = os.environ.get("MIDLE_TEST_ROBOSUITE")


def examples_module():
    spec = importlib.util.spec_from_file_location("make_examples", ROOT / "data/examples/make_examples.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("make_examples", module)
    spec.loader.exec_module(module)
    return module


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

def test_datasets_of_different_lengths_are_cut_to_the_shortest_with_a_warning(cli, store, tmp_path) -> None:
    path = tmp_path / "uneven.hdf5"
    with h5py.File(path, "w") as f:
        f["data/demo_0/obs/robot0_eef_pos"] = np.cumsum(np.full((10, 3), 0.01), 0)
        f["data/demo_0/actions"] = np.zeros((6, 7))
        f["data"].attrs["env_args"] = json.dumps({"env_kwargs": {"control_freq": 5}})
    out = ingest(cli, store, str(path), "--mapping", str(EXAMPLES / "robomimic.toml"))
    assert out["frames"] == 5 and out["rows_in"] == 6
    assert any("demo_0: the mapped datasets differ in length (obs/robot0_eef_pos 10, actions 6); rows after the first 6 are not used" in w
               for w in out["warnings"]), out["warnings"]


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
