"""Kinematic replay: end-effector positions from recorded simulator states and the demo's MJCF.

A robosuite recording stores, per step, the flattened simulator state ``[time, qpos, qvel]``
(mujoco-py's layout; ``[qpos, qvel]`` without the time is accepted too) and, per demo, the
model it ran (``model_file``: the MJCF text, or a file name in the recording's ``models/``
folder). The mesh and texture files that MJCF names sit on the recording machine, so the
model is compiled without them: mesh and height-field geoms become tiny spheres in place
(a body's frame is set by its ``pos``/``quat`` and joints, never by its geoms, so site
positions are unchanged) and file textures are dropped. With ``--assets DIR`` the files are
looked up in DIR instead, by the longest tail of their recorded path that exists there.
Attributes written as Python lists (``pos="[0, 0, 0.005]"``, seen in robosuite 1.0 files) are
read as the numbers they hold.
"""

from __future__ import annotations

import hashlib
import re
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import contain

_LIST = re.compile(r"^\s*\[([^\[\]]*)\]\s*$")
FILE_ASSETS = ("mesh", "hfield", "skin")


def _find(assets: Path, recorded: str) -> Path | None:
    """The file of ``assets`` matching the longest tail of a recorded path (after its last '..'), never one outside ``assets``."""
    parts = [p for p in Path(recorded.replace("\\", "/")).parts if p not in ("/", ".")]
    if ".." in parts:
        parts = parts[len(parts) - parts[::-1].index(".."):]
    for k in range(len(parts)):
        candidate = contain.safe_join(assets, "/".join(parts[k:]))
        if candidate is not None and candidate.is_file():
            return candidate
    return None


def _file_attrs(el: ET.Element) -> dict[str, str]:
    """An element's file references: ``file`` and the cube/skybox faces ``fileright``, ``fileleft``, ..."""
    return {k: v for k, v in el.attrib.items() if k.startswith("file")}


def strip_model(xml: str, assets: Path | None, where: str) -> str:
    """The MJCF with its external files removed (or pointed into ``assets``) and list attributes repaired."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise InvalidInputError(f"{where}: model_file is not valid MJCF XML ({exc})") from None
    for el in root.iter():
        for key, value in el.attrib.items():
            match = _LIST.match(value)
            if match:
                el.set(key, " ".join(v.strip() for v in match[1].split(",")))
    if root.find(".//include") is not None:
        raise InvalidInputError(f"{where}: model_file uses <include>, whose files are not in the recording; fix: inline them")
    for compiler in root.iter("compiler"):
        for key in ("meshdir", "texturedir", "assetdir"):
            compiler.attrib.pop(key, None)
    removed = _point_files(root, assets, where)
    for mat in root.iter("material"):
        if f"texture:{mat.get('texture')}" in removed:
            del mat.attrib["texture"]
    for geom in root.iter("geom"):
        ref = geom.get("mesh") or geom.get("hfield")
        kind = "mesh" if geom.get("mesh") else "hfield"
        if ref is not None and f"{kind}:{ref}" in removed:
            for key in ("mesh", "hfield", "fromto"):
                geom.attrib.pop(key, None)
            geom.set("type", "sphere")
            geom.set("size", "0.001")
    return ET.tostring(root, encoding="unicode")


def _point_files(root: ET.Element, assets: Path | None, where: str) -> set[str]:
    """Point every file reference into ``assets`` or drop its asset (``tag:name`` returned); refuse what cannot be dropped."""
    parents = {child: parent for parent in root.iter() for child in parent}
    removed: set[str] = set()
    for el in list(root.iter()):
        refs = _file_attrs(el)
        if not refs:
            continue
        if el.tag == "model":
            raise InvalidInputError(f"{where}: model_file uses <model file='{refs.get('file', '')}'>, a nested model whose files "
                                    "cannot be checked; nothing was read; fix: inline it")
        found = {k: _find(assets, v) if assets else None for k, v in refs.items()}
        if all(f is not None for f in found.values()):
            for key, file in found.items():
                el.set(key, str(file.resolve()))  # type: ignore[union-attr]
        elif el.tag in FILE_ASSETS or el.tag == "texture":
            removed.add(f"{el.tag}:{el.get('name') or Path(next(iter(refs.values()))).stem}")
            parents[el].remove(el)
        else:
            missing = ", ".join(f"{k}='{refs[k]}'" for k, f in found.items() if f is None)
            raise InvalidInputError(f"{where}: model_file's <{el.tag}> names {missing}, not a file in --assets "
                                    f"{assets if assets else '(none given)'}; nothing was read; fix: put it in --assets DIR")
    return removed


def referenced_files(xml: str, assets: Path | None) -> list[Path]:
    """The --assets files a demo's MJCF points at (they shape the replay, so the demos id hashes them)."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError:
        return []
    if assets is None:
        return []
    out = {f for el in root.iter() for v in _file_attrs(el).values() if (f := _find(assets, v)) is not None}
    return sorted(out)


@lru_cache(maxsize=16)
def _compile(key: str, xml: str, where: str) -> Any:
    import mujoco

    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise InvalidInputError(f"{where}: MuJoCo cannot compile model_file ({str(exc).splitlines()[0]}); fix: --assets DIR") from None


def model(xml: str, assets: Path | None, where: str) -> Any:
    """The compiled MuJoCo model of a demo's MJCF (cached by content)."""
    stripped = strip_model(xml, assets, where)
    return _compile(hashlib.sha256(stripped.encode()).hexdigest(), stripped, where)


def site_names(m: Any) -> list[str]:
    """The named sites of a model."""
    import mujoco

    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i) or "" for i in range(m.nsite)]


def site_positions(m: Any, states: np.ndarray, site: str, where: str) -> np.ndarray:
    """(N, 3) world positions (m) of a site over recorded states (N, 1 + nq + nv [+ na]) or (N, nq + nv)."""
    import mujoco

    names = site_names(m)
    if site not in names:
        raise InvalidInputError(f"{where}: the model has no site '{site}'; its sites: {', '.join(n for n in names if n)[:600]}")
    width = states.shape[1]
    if width in (1 + m.nq + m.nv, 1 + m.nq + m.nv + m.na):
        qpos = states[:, 1 : 1 + m.nq]
    elif width in (m.nq + m.nv, m.nq + m.nv + m.na):
        qpos = states[:, : m.nq]
    else:
        raise InvalidInputError(
            f"{where}: states has {width} columns, but the model needs 1 + nq + nv = {1 + m.nq + m.nv} (nq {m.nq}, nv {m.nv}); "
            "fix: give the model_file the demo was recorded with"
        )
    data = mujoco.MjData(m)
    sid = names.index(site)
    out = np.empty((len(states), 3))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(m, data)
        out[i] = data.site_xpos[sid]
    return out
