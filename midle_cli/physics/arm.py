"""The 7-DOF arm: its constants and its MJCF, written here from capsules, spheres and boxes.

Kinematics (home pose, world frame, metres): the base stands at (-0.15, 0, 0) on the table
(top at z = 0); the shoulder is at (-0.15, 0, 0.2), level with the goal plane; the upper arm
rises to the elbow at (0.5, 0, 0.7); the forearm and hand hang straight down to the
end-effector site at the diamond's centre (0.5, 0, 0.2). Joints: j1 base yaw (z), j2 shoulder
pitch, j3 upper-arm roll, j4 elbow pitch, j5 forearm roll, j6 wrist pitch, j7 hand roll.

In this pose the position Jacobian of (j1, j2, j4) is diagonal: the base yaw moves the end
effector along y (lever 0.65 m), the shoulder along z (0.65 m) and the elbow along x (0.5 m).
That is why a weak elbow makes the arm lag along x (`bias-x`) and a weak base motor along y
(`bias-y`). The reach, 0.32 to 1.32 m from the shoulder axis, covers the diamond and the demo
start box (centre +- 0.3 m in x and y).

Every moving body is gravity-compensated (as an arm's controller does); each joint has a
velocity servo, damping, armature and limits; contacts are off (the arm moves above the table),
so `implicitfast` at 2 ms is stable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from midle_cli.tasks.robot_arm import RobotArm

JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6", "j7")
WEAK_JOINT = {"bias-x": "j4", "bias-y": "j1"}
"""The defective motor of each condition: the elbow lags along x, the base yaw along y."""
BASE = np.array([-0.15, 0.0, 0.0])
SHOULDER = BASE + (0.0, 0.0, 0.2)
ELBOW = np.array([0.5, 0.0, 0.7])
WRIST = np.array([0.5, 0.0, 0.33])
SITE = np.array([0.5, 0.0, 0.2])
HOME_LEVER = {"j1": 0.65, "j2": 0.65, "j4": 0.5}
"""|d site / d q| (m/rad) of the three position joints in the home pose."""


@dataclass(frozen=True)
class ArmSpec:
    """Physical and control constants of the MuJoCo arm (SI units)."""

    timestep: float = 0.002
    """Physics step (s)."""
    substeps: int = 10
    """Physics steps between two damped-least-squares updates (20 ms: a 50 Hz controller)."""
    kv: float = 200.0
    """Velocity-servo gain of every motor (N m s / rad)."""
    damping: float = 0.2
    """Passive joint damping (N m s / rad)."""
    armature: float = 0.08
    """Rotor inertia reflected through each gearbox (kg m^2)."""
    friction: float = 0.0
    """Friction loss of a healthy joint (N m); the servos' stiffness makes it negligible."""
    defect: str = "torque"
    """How the weak motor fails: 'torque' (it loses a constant torque against its commanded direction)
    or 'friction' (a dragging joint, MuJoCo friction loss of the same size)."""
    defect_speed: float = 0.3
    """End-effector speed (m/s) the weak motor loses along its axis: B*|w*|/dt = 0.4 * 0.15 / 0.2."""
    defect_onset: float = 0.03
    """Commanded speed of the weak joint (rad/s) at which its torque loss reaches tanh(1) = 76% of the full loss."""
    dls_damping: float = 0.02
    """Damping lambda of the least-squares inverse (m)."""
    posture_gain: float = 2.0
    """Null-space pull of the joints back to the home pose (1/s)."""
    redundant_weight: float = 40.0
    """Joint-space weight of j3, j5, j6, j7: the position task is carried by j1, j2, j4."""
    max_joint_speed: float = 4.0
    """Bound of each joint-velocity command (rad/s)."""

    def defect_torque(self, condition: str) -> float:
        """Torque (N m) the weak joint loses, sized so its servo runs ``defect_speed`` slower at the site."""
        return self.defect_speed / HOME_LEVER[WEAK_JOINT[condition]] * (self.kv + self.damping)


def _v(a: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(f"{float(c):.6g}" for c in a)


def _goal_markers(task: RobotArm) -> str:
    """Translucent spheres of the goal tolerance at the goals, with posts down to the table."""
    lines = []
    for i, g in enumerate(task.goals().numpy()):
        lines.append(
            f'<site name="goal{i}" type="sphere" pos="{_v(g)}" size="{task.goal_tolerance:.6g}" rgba="0.95 0.55 0.1 0.45"/>'
        )
        lines.append(f'<geom name="post{i}" type="cylinder" fromto="{_v((g[0], g[1], 0.0))} {_v(g)}" size="0.003" '
                     'rgba="0.95 0.55 0.1 0.6" contype="0" conaffinity="0" mass="0"/>')
    return "\n    ".join(lines)


def mjcf(task: RobotArm, spec: ArmSpec) -> str:
    """The arm, the table and the task's goal markers as an MJCF string."""
    weak = WEAK_JOINT[task.condition]
    upper = ELBOW - SHOULDER
    axis3 = upper / np.linalg.norm(upper)
    weak_friction = spec.defect_torque(task.condition) if spec.defect == "friction" else 0.0
    frictions = {j: weak_friction if j == weak else spec.friction for j in JOINTS}
    ranges = {"j1": (-2.4, 2.4), "j2": (-1.6, 1.6), "j3": (-2.6, 2.6), "j4": (-2.4, 1.2),
              "j5": (-2.6, 2.6), "j6": (-1.8, 1.8), "j7": (-2.9, 2.9)}
    joint = {j: f'name="{j}" frictionloss="{frictions[j]:.6g}" range="{ranges[j][0]} {ranges[j][1]}"' for j in JOINTS}
    actuators = "\n    ".join(f'<velocity name="m{j[1]}" joint="{j}" kv="{spec.kv:.6g}"/>' for j in JOINTS)
    actuators += f'\n    <motor name="defect" joint="{weak}" gear="1"/>'
    return f"""<mujoco model="midle-arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{spec.timestep:.6g}" integrator="implicitfast" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <joint type="hinge" damping="{spec.damping:.6g}" armature="{spec.armature:.6g}" solreffriction="{2 * spec.timestep:.6g} 1"/>
    <geom contype="0" conaffinity="0" material="link"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.62 0.72" rgb2="0.12 0.14 0.18" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.38" rgb2="0.27 0.29 0.33" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
    <material name="table" rgba="0.55 0.44 0.33 1" specular="0.1"/>
    <material name="link" rgba="0.85 0.86 0.9 1"/>
    <material name="joint" rgba="0.2 0.22 0.26 1"/>
    <material name="weak" rgba="0.8 0.15 0.12 1"/>
  </asset>
  <worldbody>
    <light pos="0.6 -0.8 2.2" dir="-0.2 0.35 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <light pos="-1 1 2" dir="0.5 -0.5 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor"/>
    <geom name="table" type="box" pos="0.35 0 -0.02" size="0.65 0.55 0.02" material="table"/>
    <geom name="legs" type="box" pos="0.35 0 -0.385" size="0.6 0.5 0.345" rgba="0.45 0.36 0.28 1"/>
    {_goal_markers(task)}
    <body name="base" pos="{_v(BASE)}">
      <geom type="cylinder" fromto="0 0 0 0 0 0.12" size="0.08" material="joint"/>
      <body name="l1" pos="0 0 0.12" gravcomp="1">
        <joint {joint["j1"]} axis="0 0 1"/>
        <geom type="cylinder" fromto="0 0 0 0 0 0.08" size="0.06" mass="2" material="{'weak' if weak == 'j1' else 'link'}"/>
        <body name="l2" pos="0 0 0.08" gravcomp="1">
          <joint {joint["j2"]} axis="0 1 0"/>
          <geom type="sphere" size="0.065" mass="1" material="joint"/>
          <body name="l3" gravcomp="1">
            <joint {joint["j3"]} axis="{_v(axis3)}"/>
            <geom type="capsule" fromto="0 0 0 {_v(upper)}" size="0.045" mass="1.5" material="link"/>
            <body name="l4" pos="{_v(upper)}" gravcomp="1">
              <joint {joint["j4"]} axis="0 1 0"/>
              <geom type="sphere" size="0.055" mass="0.5" material="{'weak' if weak == 'j4' else 'joint'}"/>
              <body name="l5" gravcomp="1">
                <joint {joint["j5"]} axis="0 0 -1"/>
                <geom type="capsule" fromto="0 0 0 {_v(WRIST - ELBOW)}" size="0.038" mass="1" material="link"/>
                <body name="l6" pos="{_v(WRIST - ELBOW)}" gravcomp="1">
                  <joint {joint["j6"]} axis="0 1 0"/>
                  <geom type="sphere" size="0.036" mass="0.3" material="joint"/>
                  <body name="l7" gravcomp="1">
                    <joint {joint["j7"]} axis="0 0 -1"/>
                    <geom type="box" pos="0 0 -0.045" size="0.035 0.05 0.02" mass="0.3" material="joint"/>
                    <geom type="box" pos="0 0.035 -0.095" size="0.012 0.008 0.035" mass="0.05" material="link"/>
                    <geom type="box" pos="0 -0.035 -0.095" size="0.012 0.008 0.035" mass="0.05" material="link"/>
                    <site name="ee" pos="{_v(SITE - WRIST)}" size="0.012" rgba="0.1 0.6 0.95 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""
