"""The physical robot arm: a MuJoCo 7-DOF arm that executes the robot-arm task's commands.

The human's internal model stays the paper's linear one, x' = x + B (u - sign(x - x_g) * w);
this package gives the task a rigid-body arm to move instead of that model (`physics = "mujoco"`).

How the paper's B* and w* map onto the arm:

- **B*** sets the command units. A command u (the human's uH, the robot's uR and the executed u
  are the same quantities as in the linear task) asks the end effector for the velocity
  v = (B* / dt) * u, i.e. 2 m/s per unit with B* = 0.4 and dt = 0.2 s, so that a healthy arm moves
  x' = x + B* u. A weighted damped-least-squares inverse of the site Jacobian (updated at 50 Hz)
  turns v into joint-velocity servo commands; measured: B = 0.38-0.39 on the healthy axes.
- **w*** is the weak motor. `bias-x` weakens the elbow (in the home pose it alone moves the end
  effector along x), `bias-y` the base yaw (y). The weak motor delivers its servo torque minus a
  constant tau_d in the direction it is commanded to turn (a worn gear stage or a weak phase; the
  loss ramps in as tanh(qdot_cmd / 0.03 rad/s)), a joint torque that MuJoCo integrates with the
  arm's inertia, damping and limits. tau_d is sized so
  that the servo settles (B* |w*| / dt) = 0.3 m/s slower at the end effector along the axis
  (`ArmSpec.defect_speed`). Per step the arm then moves x' ~ x + B* (u - sign(u_axis) |w*| e_axis).
  A person commands toward the goal, so -sign(u_axis) = sign(x - x_g) on the axis, and this is the
  paper's x' = x + B* (u - sign(x - x_g) * w*) with w* = -0.15 e_axis: the arm lags, and when the
  command toward the goal is weaker than the loss the motor is back-driven away from it.
- A dragging joint (MuJoCo friction loss, `ArmSpec(defect="friction")`) is the other physical
  reading; friction can only stop a joint, so commands below the loss leave the arm standing where
  the paper's model moves it back, and a least-squares fit of the linear model then finds B_axis
  about 0.26 (35% below B*) and |w_axis| about 0.085. The torque loss fits B within 20% and w
  within 16% over seeds 0-3 with 20 demos (tests/test_physics_fit.py), so it is the default.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from midle_cli.errors import UsageError
from midle_cli.rollout import Dynamics, LinearDynamics
from midle_cli.tasks import Task

if TYPE_CHECKING:
    from midle_cli.physics.arm import ArmSpec

PHYSICS = ("linear", "mujoco")
"""Names of the physics a task can be simulated with."""
PHYSICAL_TASKS = ("robot-arm",)
"""Tasks that have a physical (MuJoCo) model."""


def check_physics(task: str, physics: str) -> None:
    """Raise a UsageError unless ``physics`` is known and available for ``task``."""
    if physics not in PHYSICS:
        raise UsageError(f"unknown physics '{physics}'; valid physics: {', '.join(PHYSICS)}; fix: --physics linear")
    if physics == "mujoco" and task not in PHYSICAL_TASKS:
        raise UsageError(
            f"task {task} has no physical model, so --physics mujoco cannot simulate it; "
            f"tasks with one: {', '.join(PHYSICAL_TASKS)}; fix: --physics linear, or --task robot-arm"
        )


def make_dynamics(task: Task, name: str, episodes: int, spec: ArmSpec | None = None) -> Dynamics:
    """The Dynamics called ``name`` ('linear' or 'mujoco') for ``episodes`` episodes of ``task``."""
    check_physics(task.name, name)
    if name == "linear":
        return LinearDynamics(task)
    from midle_cli.physics.control import MujocoArm
    from midle_cli.tasks.robot_arm import RobotArm

    if not isinstance(task, RobotArm):
        raise TypeError(f"task {task.name} is registered as physical but is not a RobotArm")
    return MujocoArm(task, episodes, spec)


__all__ = ["PHYSICAL_TASKS", "PHYSICS", "check_physics", "make_dynamics"]
