"""The MuJoCo arm: its model, reach, velocity control, the weak motor, the factory and instability."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from midle_cli.errors import EXIT_INVALID_INPUT, SimulationError, UsageError
from midle_cli.physics import make_dynamics
from midle_cli.physics.arm import JOINTS, ArmSpec, mjcf
from midle_cli.physics.control import MujocoArm, build_model
from midle_cli.physics.engine import mujoco
from midle_cli.rollout import LinearDynamics
from midle_cli.tasks.base import TaskState
from midle_cli.tasks.lunar_lander import LunarLander
from midle_cli.tasks.robot_arm import RobotArm


def start(x: list[list[float]]) -> TaskState:
    x0 = torch.tensor(x, dtype=torch.float64)
    return TaskState(x0, torch.zeros(len(x), dtype=torch.int64), x0.clone())


def step_once(condition: str, u: list[float], episodes: int = 1) -> np.ndarray:
    """Site displacement (3,) of the second control step of command u from the diamond's centre."""
    arm = MujocoArm(RobotArm(condition=condition), episodes)
    state = arm.reset(start([[0.5, 0.0, 0.2]] * episodes))
    command = torch.tensor([u] * episodes, dtype=torch.float64)
    x1 = arm.next_state(state, command)
    x2 = arm.next_state(state._replace(x=x1), command)
    return (x2 - x1)[0].numpy()


def test_model_is_seven_limited_damped_hinges_from_simple_shapes() -> None:
    xml = mjcf(RobotArm(), ArmSpec())
    model = build_model(RobotArm(), ArmSpec())
    assert "mesh" not in xml and "file=" not in xml
    assert model.njnt == 7 and all(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE) and model.jnt_limited.all()
    assert (model.dof_damping > 0).all() and (model.dof_armature > 0).all()
    assert model.opt.timestep == 0.002 and model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.nu == len(JOINTS) + 1  # seven velocity servos and the weak motor's missing torque
    goals = [model.site(f"goal{i}").pos for i in range(4)]
    assert np.allclose(goals, RobotArm().goals().numpy())


def test_site_reaches_the_diamond_and_the_demo_start_box() -> None:
    task = RobotArm()
    targets = np.vstack([task.goals().numpy(), [[0.5 + dx, dy, 0.2] for dx in (-0.28, 0.3) for dy in (-0.3, 0.3)]])
    arm = MujocoArm(task, len(targets))
    reached = arm.reset(start(targets.tolist())).x.numpy()
    assert np.abs(reached - targets).max() < 2e-3


@pytest.mark.parametrize("condition, healthy, weak", [("bias-x", 1, 0), ("bias-y", 0, 1)])
def test_healthy_axes_follow_b_star_and_the_weak_axis_lags(condition: str, healthy: int, weak: int) -> None:
    u = np.zeros(3)
    u[healthy] = 0.2
    moved = step_once(condition, u.tolist())
    assert moved[healthy] == pytest.approx(0.4 * 0.2, rel=0.15)  # B* u on a healthy axis (the weak joint drags a little)
    u = np.zeros(3)
    u[weak] = 0.3
    lag = 0.4 * 0.3 - step_once(condition, u.tolist())[weak]
    assert lag == pytest.approx(0.4 * 0.15, rel=0.2)  # B* |w*| = 0.06 m lost per step along the defect's axis
    u[weak] = -0.3
    assert -0.4 * 0.3 - step_once(condition, u.tolist())[weak] == pytest.approx(-lag, rel=0.1)  # both directions


def test_weak_motor_is_back_driven_by_small_commands() -> None:
    moved = step_once("bias-x", [0.05, 0.0, 0.0])
    assert moved[0] < 0.0  # the paper's model: 0.4 * (0.05 - 0.15) = -0.04


def test_episodes_are_independent_and_deterministic() -> None:
    arm = MujocoArm(RobotArm(), 3)
    first = start([[0.5, 0.0, 0.2], [0.4, 0.1, 0.2], [0.5, 0.0, 0.2]])
    state = arm.reset(first)
    u = torch.tensor([[0.2, 0.1, 0.0], [0.0, -0.2, 0.05], [0.2, 0.1, 0.0]], dtype=torch.float64)
    x = arm.next_state(state, u)
    assert torch.equal(x[0], x[2]) and not torch.allclose(x[0], x[1])
    again = arm.reset(first)
    assert torch.equal(arm.next_state(again, u), x)


def test_make_dynamics_names_and_errors() -> None:
    assert isinstance(make_dynamics(RobotArm(), "linear", 4), LinearDynamics)
    assert isinstance(make_dynamics(RobotArm(), "mujoco", 4), MujocoArm)
    with pytest.raises(UsageError, match="task lunar-lander has no physical model.*tasks with one: robot-arm"):
        make_dynamics(LunarLander(), "mujoco", 4)
    with pytest.raises(UsageError, match="unknown physics 'bullet'; valid physics: linear, mujoco"):
        make_dynamics(RobotArm(), "bullet", 4)


def test_unstable_simulation_names_episode_and_step() -> None:
    unstable = ArmSpec(timestep=0.02, substeps=1, kv=1e9, armature=1e-9, max_joint_speed=1e9)
    arm = MujocoArm(RobotArm(), 2, unstable)
    state = arm.reset(start([[0.5, 0.0, 0.2]] * 2))
    with pytest.raises(SimulationError, match=r"unstable in episode 0 at step 0 .*mjWARN_BADQACC.*fix:") as info:
        arm.next_state(state, torch.full((2, 3), 3.0, dtype=torch.float64))
    assert info.value.exit_code == EXIT_INVALID_INPUT


def test_non_finite_commands_are_an_error() -> None:
    arm = MujocoArm(RobotArm(), 2)
    state = arm.reset(start([[0.5, 0.0, 0.2]] * 2))
    u = torch.zeros(2, 3, dtype=torch.float64)
    u[1, 0] = float("nan")
    with pytest.raises(SimulationError, match="episode 1 at step 0"):
        arm.next_state(state, u)
