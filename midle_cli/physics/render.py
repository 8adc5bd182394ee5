"""Offscreen pictures of the arm following an end-effector trajectory, as numpy images.

The arm is posed kinematically at every recorded end-effector position (the same weighted
least-squares inverse as the controller), so any robot-arm trajectory can be drawn, whichever
physics produced it. The path so far is drawn as a blue line, the current goal in bright orange.
Rendering needs an OpenGL backend: MUJOCO_GL=egl (the default here; libEGL, e.g. Debian's
libegl1 with Mesa) or MUJOCO_GL=osmesa (software; libOSMesa, Debian's libosmesa6). Without one,
RenderBackendError says which library is missing. Nothing here writes files.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from typing import Any

import numpy as np

from midle_cli.errors import RenderBackendError
from midle_cli.physics.arm import ArmSpec
from midle_cli.physics.control import ArmKinematics, build_model
from midle_cli.physics.engine import mujoco
from midle_cli.tasks.robot_arm import RobotArm

BACKENDS = {"egl": "libEGL (apt install libegl1)", "osmesa": "libOSMesa (apt install libosmesa6)",
            "glfw": "a display (DISPLAY) and libGL"}
PATH_RGBA = np.array([0.15, 0.55, 0.95, 1.0], dtype=np.float32)


def backend() -> str:
    """The OpenGL backend rendering will use: MUJOCO_GL, or egl when it is unset."""
    return (os.environ.get("MUJOCO_GL") or "egl").strip().lower()


def _context(width: int, height: int) -> Any:
    """An offscreen OpenGL context of the chosen backend, made current."""
    name = backend()
    if name not in BACKENDS:
        raise RenderBackendError(f"MUJOCO_GL={name!r} is not an offscreen backend; expected one of {', '.join(BACKENDS)}; "
                                 "fix: MUJOCO_GL=egl or MUJOCO_GL=osmesa")
    try:
        if name == "egl":
            from mujoco.egl import GLContext
        elif name == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # glfw reports a missing display as warnings, then fails below
            ctx = GLContext(width, height)
            ctx.make_current()
    except Exception as exc:  # noqa: BLE001 - any failure of the GL stack means "no backend"
        raise _no_backend(name, exc) from None
    return ctx


def _no_backend(name: str, exc: BaseException) -> RenderBackendError:
    other = "osmesa" if name != "osmesa" else "egl"
    reason = f"{type(exc).__name__}: {exc}".splitlines()[0][:160]
    return RenderBackendError(
        f"cannot render offscreen: OpenGL backend MUJOCO_GL={name} is unavailable ({reason}); it needs {BACKENDS[name]}; "
        f"fix: install it, or try MUJOCO_GL={other} ({BACKENDS[other]})"
    )


class ArmPainter:
    """Renders the arm of one task at recorded end-effector positions."""

    def __init__(self, task: RobotArm, width: int = 320, height: int = 240, spec: ArmSpec | None = None):
        self.task, self.width, self.height = task, width, height
        self.model = build_model(task, spec or ArmSpec())
        self.model.vis.global_.offwidth = max(width, 64)
        self.model.vis.global_.offheight = max(height, 64)
        self.kin = ArmKinematics(self.model, spec or ArmSpec())
        self.data = mujoco.MjData(self.model)
        self._gl = _context(width, height)
        try:
            self.con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        except Exception as exc:  # noqa: BLE001 - e.g. a context that cannot make a framebuffer
            self._gl.free()
            raise _no_backend(backend(), exc) from None
        self.scene = mujoco.MjvScene(self.model, maxgeom=4000)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.lookat[:] = (0.35, 0.0, 0.3)
        self.camera.distance, self.camera.azimuth, self.camera.elevation = 1.75, 145.0, -30.0

    def close(self) -> None:
        """Release the OpenGL context."""
        self.con.free()
        self._gl.free()

    def frame(self, x: np.ndarray, goal: np.ndarray, t: int, label: str = "") -> np.ndarray:
        """(height, width, 3) uint8 picture of the arm at x[t], with the path x[:t + 1] and goal[t]."""
        self.kin.place([self.data], x[t][None])
        mujoco.mj_forward(self.model, self.data)
        mujoco.mjv_updateScene(self.model, self.data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        for a, b in zip(x[: t], x[1 : t + 1]):
            self._add(mujoco.mjtGeom.mjGEOM_CAPSULE, PATH_RGBA, a, b, 0.004)
        self._add(mujoco.mjtGeom.mjGEOM_SPHERE, np.array([1.0, 0.45, 0.0, 0.9], dtype=np.float32), goal[t], goal[t],
                  self.task.goal_tolerance * 0.6)
        viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        mujoco.mjr_render(viewport, self.scene, self.con)
        if label:
            mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, viewport, label, "", self.con)
        rgb = np.zeros((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, viewport, self.con)
        return np.flipud(rgb).copy()

    def _add(self, kind: int, rgba: np.ndarray, a: np.ndarray, b: np.ndarray, width: float) -> None:
        if self.scene.ngeom >= self.scene.maxgeom:
            return
        geom = self.scene.geoms[self.scene.ngeom]
        mujoco.mjv_initGeom(geom, kind, np.array([width, 0.0, 0.0]), np.asarray(a, dtype=np.float64), np.eye(3).ravel(), rgba)
        if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            mujoco.mjv_connector(geom, kind, width, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
        self.scene.ngeom += 1


def pick_steps(steps: int, count: int) -> list[int]:
    """``count`` step indices spread evenly from the first to the last of ``steps``."""
    return sorted({round(i) for i in np.linspace(0, steps - 1, max(1, min(count, steps)))})


def render_frames(task: RobotArm, x: np.ndarray, goal: np.ndarray, steps: list[int], width: int = 320, height: int = 240,
                  spec: ArmSpec | None = None) -> list[np.ndarray]:
    """Pictures (height, width, 3) of the arm at the given steps of a trajectory x (T, 3) with goals (T, 3)."""
    with contextlib.closing(ArmPainter(task, width, height, spec)) as painter:
        return [painter.frame(x, goal, t, f"t = {t * task.dt:.1f} s") for t in steps]


def frame_strip(task: RobotArm, x: np.ndarray, goal: np.ndarray, frames: int = 6, width: int = 320, height: int = 240,
                gap: int = 4) -> np.ndarray:
    """(height, frames * (width + gap) - gap, 3) uint8 strip of evenly spaced pictures of an episode."""
    pictures = render_frames(task, np.asarray(x, dtype=np.float64), np.asarray(goal, dtype=np.float64),
                             pick_steps(len(x), frames), width, height)
    strip = np.full((height, len(pictures) * (width + gap) - gap, 3), 255, dtype=np.uint8)
    for i, picture in enumerate(pictures):
        strip[:, i * (width + gap) : i * (width + gap) + width] = picture
    return strip
