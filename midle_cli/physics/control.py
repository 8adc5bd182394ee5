"""End-effector velocity control of the MuJoCo arm, batched over episodes.

One MjModel is shared by all episodes, each of which has its own MjData. Every control step
(the task's dt) turns the executed command u (E, 3) into the end-effector velocity
v = (B*/dt) * u, so that a healthy arm moves x' = x + B* u; every `substeps` physics steps a
weighted damped-least-squares inverse of the site Jacobian turns v into joint-velocity
commands for the servos, plus a null-space pull back to the home pose. MuJoCo steps the
physics in C between two updates: no Python runs per physics step.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from midle_cli.errors import SimulationError, UsageError
from midle_cli.physics.arm import JOINTS, WEAK_JOINT, ArmSpec, mjcf
from midle_cli.physics.engine import mujoco
from midle_cli.tasks.base import TaskState
from midle_cli.tasks.robot_arm import RobotArm

BAD = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
       mujoco.mjtWarning.mjWARN_BADCTRL)


def build_model(task: RobotArm, spec: ArmSpec) -> mujoco.MjModel:
    """Compile the arm for the task's condition and goals."""
    return mujoco.MjModel.from_xml_string(mjcf(task, spec))


def updates_per_step(dt: float, spec: ArmSpec) -> int:
    """Controller updates (of ``substeps`` physics steps each) in one control step of ``dt`` seconds.

    Raises a UsageError when dt is not a whole number of updates: the arm would then run for another
    time than dt per step, and the command scale B*/dt would move it by another B* than the task's.
    """
    period = spec.timestep * spec.substeps
    updates = max(1, round(dt / period))
    if abs(updates * period - dt) > 1e-9 * max(dt, period):
        raise UsageError(
            f"robot-arm: task.dt = {dt:.6g} s is not a whole number of the MuJoCo arm's {period:.6g} s controller updates "
            f"(expected a multiple of {period:.6g} s; it would run {updates * period:.6g} s per step and move the arm by "
            f"another B* than the task's); fix: --set task.dt=0.2 (the default) or another multiple of {period:.6g}, "
            "or --physics linear"
        )
    return updates


class ArmKinematics:
    """The site Jacobian and the weighted damped-least-squares inverse, shared by control, reset and render."""

    def __init__(self, model: mujoco.MjModel, spec: ArmSpec):
        self.model, self.spec = model, spec
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.dofs = np.array([model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in JOINTS])
        self.low, self.high = model.jnt_range[:, 0].copy(), model.jnt_range[:, 1].copy()
        w = np.ones(len(JOINTS))
        w[[2, 4, 5, 6]] = spec.redundant_weight
        self.w_inv = 1.0 / w  # (7,) inverse joint-space weights
        self._jac = np.zeros((3, model.nv))

    def jacobian(self, data: mujoco.MjData) -> np.ndarray:
        """(3, 7) position Jacobian of the end-effector site at the data's current kinematics."""
        mujoco.mj_jacSite(self.model, data, self._jac, None, self.site)
        return self._jac[:, self.dofs].copy()

    def inverse(self, J: np.ndarray, v: np.ndarray, q: np.ndarray, posture_gain: float | None = None) -> np.ndarray:
        """Joint velocities (E, 7) for site velocities v (E, 3) at Jacobians J (E, 3, 7) and joints q (E, 7)."""
        lam2 = self.spec.dls_damping**2
        JW = J * self.w_inv[None, None, :]  # (E, 3, 7) J W^-1
        A = JW @ J.transpose(0, 2, 1) + lam2 * np.eye(3)  # (E, 3, 3)
        pinv = JW.transpose(0, 2, 1) @ np.linalg.inv(A)  # (E, 7, 3) W^-1 J' (J W^-1 J' + lam^2 I)^-1
        gain = self.spec.posture_gain if posture_gain is None else posture_gain
        posture = gain * (0.0 - q)  # (E, 7): home is q = 0
        null = posture - (pinv @ (J @ posture[..., None]))[..., 0]
        qdot = (pinv @ v[..., None])[..., 0] + null
        return np.clip(qdot, -self.spec.max_joint_speed, self.spec.max_joint_speed)

    def state(self, datas: list[mujoco.MjData], refresh: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians (E, 3, 7) and joint positions (E, 7); ``refresh`` recomputes the kinematics first."""
        J = np.empty((len(datas), 3, len(JOINTS)))
        q = np.empty((len(datas), len(JOINTS)))
        for e, data in enumerate(datas):
            if refresh:
                mujoco.mj_kinematics(self.model, data)
                mujoco.mj_comPos(self.model, data)
            J[e] = self.jacobian(data)
            q[e] = data.qpos[self.dofs]
        return J, q

    def site_positions(self, datas: list[mujoco.MjData]) -> np.ndarray:
        """(E, 3) the site positions at the data's joint positions (kinematics recomputed)."""
        out = np.empty((len(datas), 3))
        for e, data in enumerate(datas):
            mujoco.mj_kinematics(self.model, data)
            out[e] = data.site_xpos[self.site]
        return out

    def place(self, datas: list[mujoco.MjData], targets: np.ndarray, iterations: int = 100) -> np.ndarray:
        """Set the joints (kinematically) so each site reaches its target (E, 3); returns the reached positions."""
        for _ in range(iterations):
            J, q = self.state(datas)
            err = targets - np.stack([d.site_xpos[self.site] for d in datas])  # (E, 3)
            if np.abs(err).max() < 1e-6:
                break
            q_new = np.clip(q + self.inverse(J, err, q, posture_gain=0.2), self.low, self.high)
            for e, data in enumerate(datas):
                data.qpos[self.dofs] = q_new[e]
        return self.site_positions(datas)


class MujocoArm:
    """The Dynamics of the robot-arm task simulated by MuJoCo (see midle_cli.rollout.Dynamics)."""

    def __init__(self, task: RobotArm, episodes: int, spec: ArmSpec | None = None):
        self.task, self.spec = task, spec or ArmSpec()
        self.model = build_model(task, self.spec)
        self.kin = ArmKinematics(self.model, self.spec)
        self.datas = [mujoco.MjData(self.model) for _ in range(episodes)]
        self.scale = np.asarray(task.B_star) / task.dt  # (3,) site speed (m/s) per unit of command
        self.updates = updates_per_step(task.dt, self.spec)
        self.servo_gain = (self.spec.kv + self.spec.damping) / self.spec.kv
        self.weak = JOINTS.index(WEAK_JOINT[task.condition])
        self.defect_torque = self.spec.defect_torque(task.condition) if self.spec.defect == "torque" else 0.0
        self.t = 0

    def reset(self, state: TaskState) -> TaskState:
        """Place every episode's site at its start (joints at rest) and return the measured start."""
        x0 = state.x.detach().cpu().numpy()
        if len(x0) != len(self.datas):
            raise ValueError(f"MujocoArm was built for {len(self.datas)} episodes, got {len(x0)} start states")
        for data in self.datas:
            mujoco.mj_resetData(self.model, data)
        measured = self.kin.place(self.datas, x0)
        for data in self.datas:
            mujoco.mj_forward(self.model, data)
        self.t = 0
        return state._replace(x=torch.as_tensor(measured, dtype=state.x.dtype))

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        """Execute commands u (E, 3) for one control step; returns the measured site positions (E, 3)."""
        v = u.detach().cpu().numpy() * self.scale[None, :]  # (E, 3) site velocity commands
        for _ in range(self.updates):
            J, q = self.kin.state(self.datas, refresh=False)
            qdot = self.kin.inverse(J, v, q) * self.servo_gain  # (E, 7)
            loss = -self.defect_torque * np.tanh(qdot[:, self.weak] / self.spec.defect_onset)  # (E,) the weak motor's missing torque
            for e, data in enumerate(self.datas):
                data.ctrl[: len(JOINTS)] = qdot[e]
                data.ctrl[len(JOINTS)] = loss[e]
                mujoco.mj_step(self.model, data, nstep=self.spec.substeps)
        for e, data in enumerate(self.datas):
            self._check(e, data)
        self.t += 1
        return torch.as_tensor(self.kin.site_positions(self.datas), dtype=u.dtype)

    def mjstep(self, nstep: int) -> None:
        """Advance every episode ``nstep`` raw physics steps with the controls as they are (a speed reference)."""
        for data in self.datas:
            mujoco.mj_step(self.model, data, nstep=nstep)

    def _check(self, episode: int, data: mujoco.MjData) -> None:
        """Raise a SimulationError when MuJoCo flagged NaN/Inf values in this episode's last step."""
        bad = [w.name for w in BAD if data.warning[w].number > 0]
        if bad or not np.isfinite(data.qpos).all():
            raise SimulationError(
                f"MuJoCo arm became unstable in episode {episode} at step {self.t} "
                f"(t = {self.t * self.task.dt:.1f} s; MuJoCo warnings: {', '.join(bad) or 'non-finite joint positions'}); "
                "expected finite commands and accelerations; fix: check the commands for NaN/Inf, and keep the arm's "
                "ArmSpec timestep and gains at their stable defaults (2 ms, implicitfast)"
            )
