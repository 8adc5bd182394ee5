"""Ingest reads nothing outside its inputs: dataset symlinks, model_file paths and MJCF file references stay contained.

What was opened is checked two ways: Python-level opens through an audit hook, and MuJoCo's own
file reads through the compiled model (a mesh read from a planted outside file would appear in
``nmesh``; a texture in ``ntex``).
"""

from __future__ import annotations

import json
import shutil
import struct
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from conftest import script

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import contain, replay

ROOT = Path(__file__).resolve().parents[1]
LEROBOT = ROOT / "data/examples/lerobot/arm_v21"
HDF5 = ROOT / "data/examples/hdf5"


def _binary_stl() -> bytes:
    """A tetrahedron as binary STL (the form MuJoCo reads)."""
    v = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    out = b"\0" * 80 + struct.pack("<I", len(faces))
    for face in faces:
        out += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v[i]) for i in face) + b"\0\0"
    return out


STL = _binary_stl()


def _png() -> bytes:
    """A 2x2 RGB PNG, so a texture MuJoCo did read would compile."""
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.new("RGB", (2, 2), (200, 10, 10)).save(out, format="PNG")
    return out.getvalue()


PNG = _png()

_OPENED: list[str] = []


def _hook(event: str, args: tuple) -> None:
    if event == "open" and args and isinstance(args[0], (str, bytes, Path)):
        _OPENED.append(str(args[0] if not isinstance(args[0], bytes) else args[0].decode(errors="replace")))


sys.addaudithook(_hook)  # audit hooks cannot be removed; this one only appends while a test records


@contextmanager
def opened() -> Iterator[list[str]]:
    """The paths Python opened inside the block."""
    start = len(_OPENED)
    seen: list[str] = []
    yield seen
    seen.extend(_OPENED[start:])


def _resolved(paths: list[str]) -> set[Path]:
    return {Path(p).resolve() for p in paths}


def test_a_symlink_leaving_a_lerobot_dataset_is_exit_3_naming_it_and_nothing_is_read(cli, store, tmp_path) -> None:
    secret = tmp_path / "secret.md"
    secret.write_text("private text\n")
    data = tmp_path / "ds"
    shutil.copytree(LEROBOT, data)
    (data / "README.md").symlink_to(secret)
    (data / "meta" / "extra").symlink_to(tmp_path, target_is_directory=True)
    with opened() as seen:
        result = cli("ingest", str(data), "--mapping", str(ROOT / "data/examples/lerobot/mapping.toml"), "--task", "robot-arm",
                     "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert "2 symlink(s) point outside the dataset folder" in result.stderr
    assert str(data / "README.md") in result.stderr and str(data / "meta/extra") in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert secret.resolve() not in _resolved(seen)
    assert not (store / "demos").exists()


def test_a_symlink_inside_the_dataset_is_followed_and_its_text_kept(cli, store, tmp_path) -> None:
    data = tmp_path / "ds"
    shutil.copytree(LEROBOT, data)
    (data / "NOTES.md").write_text("notes\n")
    (data / "README.md").symlink_to(data / "NOTES.md")
    result = cli("ingest", str(data), "--mapping", str(ROOT / "data/examples/lerobot/mapping.toml"), "--task", "robot-arm",
                 "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    import pyarrow.parquet as pq

    files = pq.read_table(Path(json.loads(result.stdout)["artifact"]["path"]) / "raw/000-files.parquet").to_pydict()
    assert dict(zip(files["path"], files["text"]))["README.md"] == "notes\n"


def test_folder_files_names_every_escaping_link_and_keeps_the_rest(tmp_path) -> None:
    (tmp_path / "out.txt").write_text("x")
    ds = tmp_path / "ds"
    (ds / "a").mkdir(parents=True)
    (ds / "a/f.csv").write_text("t\n")
    (ds / ".hidden").write_text("h")
    (ds / "a/in.csv").symlink_to(ds / "a/f.csv")
    assert contain.folder_files(ds) == [ds / "a/f.csv", ds / "a/in.csv"]
    (ds / "a/abs.csv").symlink_to(tmp_path / "out.txt")
    (ds / "a/rel.csv").symlink_to("../../out.txt")
    with pytest.raises(InvalidInputError, match=r"2 symlink\(s\) point outside the dataset folder: .*a/abs.csv, .*a/rel.csv"):
        contain.folder_files(ds)


@pytest.mark.parametrize("name", ["/etc/hostname", "../outside.xml", "models/../../outside.xml", "link.xml"])
def test_a_model_file_naming_a_path_outside_models_is_exit_3_and_not_opened(cli, store, tmp_path, name) -> None:
    h5py = pytest.importorskip("h5py")
    outside = tmp_path / "outside.xml"
    outside.write_text(_arm_xml())
    rec = tmp_path / "rec"
    shutil.copytree(HDF5 / "robosuite_arm", rec)
    (rec / "models").mkdir()
    (rec / "models/link.xml").symlink_to(outside)
    with h5py.File(rec / "demo.hdf5", "r+") as f:
        for demo in f["data"]:
            f["data"][demo].attrs["model_file"] = name
    with opened() as seen:
        result = cli("ingest", str(rec / "demo.hdf5"), "--mapping", str(HDF5 / "robosuite.toml"), "--task", "robot-arm",
                     "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert f"model_file '{name}' of demo_1 names a path outside {rec / 'models'}" in result.stderr
    assert outside.resolve() not in _resolved(seen) and Path("/etc/hostname") not in _resolved(seen)
    assert not (store / "demos").exists()


def _arm_xml() -> str:
    return script(ROOT / "data/examples/make_examples.py").ARM_XML


def _xml(asset: str, geom: str = "") -> str:
    return (f'<mujoco><asset>{asset}</asset><worldbody><body name="b"><joint type="hinge"/>'
            f'<geom type="sphere" size="0.1"/>{geom}<site name="s"/></body></worldbody></mujoco>')


@pytest.fixture
def planted(tmp_path) -> tuple[Path, Path]:
    """(assets folder with a mesh and a picture, an outside folder with the same files)."""
    assets, outside = tmp_path / "assets", tmp_path / "outside"
    for folder in (assets / "meshes", outside):
        folder.mkdir(parents=True)
        (folder / "m.stl").write_bytes(STL)
        (folder / "t.png").write_bytes(PNG)
    (assets / "meshes/escape.stl").symlink_to(outside / "m.stl")
    return assets, outside


@pytest.mark.parametrize("recorded", ["{out}/m.stl", "../../outside/m.stl", "meshes/../../outside/m.stl", "meshes/escape.stl"])
def test_mesh_paths_outside_the_assets_folder_are_never_compiled_in(planted, recorded) -> None:
    assets, outside = planted
    xml = _xml(f'<mesh name="m" file="{recorded.format(out=outside)}"/>', '<geom type="mesh" mesh="m"/>')
    stripped = replay.strip_model(xml, assets, "test")
    assert str(outside) not in stripped and "file=" not in stripped
    assert replay.model(xml, assets, "test").nmesh == 0


def test_a_mesh_inside_the_assets_folder_is_compiled_by_its_path_tail(planted) -> None:
    assets, _ = planted
    xml = _xml('<mesh name="m" file="/home/rec/robot/meshes/m.stl"/>', '<geom type="mesh" mesh="m"/>')
    assert replay.model(xml, assets, "test").nmesh == 1
    assert replay.referenced_files(xml, assets) == [assets / "meshes/m.stl"]


@pytest.mark.parametrize("faces", ["fileright", "fileleft", "fileup", "filedown", "filefront", "fileback"])
def test_cube_texture_faces_outside_the_assets_folder_are_dropped(planted, faces) -> None:
    assets, outside = planted
    inside = " ".join(f'{f}="meshes/../t.png"' for f in ("fileright", "fileleft", "fileup", "filedown", "filefront", "fileback")
                      if f != faces)
    (assets / "t.png").write_bytes(PNG)
    (outside / "face.png").write_bytes(PNG)
    xml = _xml(f'<texture name="c" type="cube" {inside} {faces}="{outside}/face.png"/><material name="mt" texture="c"/>')
    stripped = replay.strip_model(xml, assets, "test")
    assert str(outside) not in stripped and "<texture" not in stripped
    assert replay.model(xml, assets, "test").ntex == 0
    all_inside = _xml('<texture name="c" type="cube" ' + " ".join(
        f'{f}="t.png"' for f in ("fileright", "fileleft", "fileup", "filedown", "filefront", "fileback")) + "/>")
    assert replay.model(all_inside, assets, "test").ntex == 1


def test_a_nested_model_and_an_unfound_flexcomp_file_are_refused(planted) -> None:
    assets, outside = planted
    with pytest.raises(InvalidInputError, match=r"test: model_file uses <model file='.*m.xml'>, a nested model .* fix: inline it"):
        replay.strip_model(_xml(f'<model name="n" file="{outside}/m.xml"/>'), assets, "test")
    flex = (f'<mujoco><worldbody><flexcomp name="f" type="mesh" file="{outside}/m.stl" dim="2"/></worldbody></mujoco>')
    with pytest.raises(InvalidInputError, match=r"test: model_file's <flexcomp> names file='.*outside/m.stl', not a file in --assets"):
        replay.strip_model(flex, assets, "test")


def test_the_demos_id_hashes_the_recordings_model_file_and_the_assets_it_uses(cli, store, tmp_path, planted) -> None:
    h5py = pytest.importorskip("h5py")
    assets, _ = planted
    rec = tmp_path / "rec"
    shutil.copytree(HDF5 / "robosuite_arm", rec)
    (rec / "models").mkdir()
    xml = _arm_xml().replace('file="/home/recorder/robosuite/models/assets/robots/toy/meshes/link1.stl"', 'file="meshes/m.stl"')
    (rec / "models/model_1.xml").write_text(xml)
    with h5py.File(rec / "demo.hdf5", "r+") as f:
        for demo in f["data"]:
            f["data"][demo].attrs["model_file"] = "model_1.xml"
    args = (str(rec / "demo.hdf5"), "--mapping", str(HDF5 / "robosuite.toml"), "--task", "robot-arm", "--store", str(store),
            "--assets", str(assets), "--json")

    def ingest() -> dict:
        result = cli("ingest", *args)
        assert result.exit_code == 0, result.stderr
        return json.loads(result.stdout)

    first = ingest()
    from midle_cli.artifacts import Store

    raw = Store(store).resolve("demos", first["artifact"]["id"]).manifest["raw_inputs"]
    assert {Path(r["path"]).name: r.get("role") for r in raw} == {"demo.hdf5": None, "model_1.xml": "referenced", "m.stl": "referenced"}
    (rec / "models/model_1.xml").write_text(xml.replace('pos="[0.3, 0, 0]"', 'pos="[0.35, 0, 0]"'))
    second = ingest()
    assert second["artifact"]["id"] != first["artifact"]["id"] and not second["up_to_date"]
    (assets / "meshes/m.stl").write_bytes(STL + b"\0")
    third = ingest()
    assert third["artifact"]["id"] not in (first["artifact"]["id"], second["artifact"]["id"])


@pytest.mark.parametrize("name", ["../outside.mcap", "/etc/hostname"])
def test_a_ros2_bag_naming_storage_files_outside_its_folder_is_exit_3(cli, store, tmp_path, name) -> None:
    pytest.importorskip("rosbags")
    bag = tmp_path / "bag"
    shutil.copytree(ROOT / "data/examples/rosbag/arm_ros2_mcap", bag)
    (tmp_path / "outside.mcap").write_bytes((bag / "arm_ros2_mcap.mcap").read_bytes())
    meta = (bag / "metadata.yaml").read_text()
    (bag / "metadata.yaml").write_text(meta.replace("- arm_ros2_mcap.mcap", f"- {name}"))
    with opened() as seen:
        result = cli("ingest", str(bag), "--mapping", str(ROOT / "data/examples/rosbag/mapping.toml"), "--task", "robot-arm",
                     "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert "relative_file_paths names files outside the bag folder" in result.stderr and name in result.stderr
    assert (tmp_path / "outside.mcap").resolve() not in _resolved(seen)
    assert not (store / "demos").exists()


def test_a_fifo_or_socket_inside_a_dataset_folder_is_refused_unopened_naming_it(tmp_path: Path) -> None:
    import os
    import socket

    root = tmp_path / "logs"
    root.mkdir()
    (root / "a.csv").write_text("t,x\n0,1\n")
    os.mkfifo(root / "b.csv")  # opened, it would block the ingest for ever
    with pytest.raises(InvalidInputError, match=r"logs: 1 entry is not a regular file \(a FIFO, socket or device\): .*logs/b.csv; "
                                                r"nothing was read; fix: remove them"):
        contain.folder_files(root)
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(root / "c.sock"))
        with pytest.raises(InvalidInputError, match=r"2 entries are not a regular file .*b.csv, .*c.sock"):
            contain.folder_files(root)
    (root / "b.csv").unlink()
    (root / "c.sock").unlink()
    (root / ".hidden").mkdir()
    assert contain.folder_files(root) == [root / "a.csv"]
