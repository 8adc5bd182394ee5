"""MuJoCo, imported so that a MUJOCO_GL setting cannot break simulation.

``import mujoco`` picks an OpenGL backend from MUJOCO_GL and fails when that backend's system
library is missing (MUJOCO_GL=osmesa without libOSMesa, for one). Simulation needs no OpenGL and
`midle_cli.physics.render` opens its own context, so the import runs with rendering disabled and
MUJOCO_GL is restored afterwards for the renderer to read.
"""

from __future__ import annotations

import os

_saved = os.environ.get("MUJOCO_GL")
os.environ["MUJOCO_GL"] = "disable"
try:
    import mujoco  # noqa: E402
finally:
    if _saved is None:
        os.environ.pop("MUJOCO_GL", None)
    else:
        os.environ["MUJOCO_GL"] = _saved

# The controller reads MuJoCo's warnings from MjData.warning and raises SimulationError; without a
# handler MuJoCo would also print each one and append it to MUJOCO_LOG.TXT in the working directory.
mujoco.set_mju_user_warning(lambda message: None)

__all__ = ["mujoco"]
