"""The checks that demos fit their task: the state's scale and the identified B against the task's."""

from __future__ import annotations

import numpy as np

from midle_cli.tasks import RobotArm
from midle_cli.tasks.checks import dynamics_warning, scale_warning, task_scale, true_B


def arm_steps(gain: float, scale: float = 1.0, n: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    x = np.array([0.5, 0.0, 0.2]) + rng.uniform(-0.3, 0.3, size=(n, 3)) * [1, 1, 0]
    u = rng.normal(size=(n, 3)) * 0.2
    return x * scale, u, (x + gain * u) * scale


def test_the_arms_scale_is_its_demo_box_and_goals() -> None:
    scale = task_scale(RobotArm())
    assert np.allclose(scale, [0.8, 0.3, 0.2], atol=0.01) and np.allclose(true_B(RobotArm()), 0.4 * np.eye(3))


def test_states_in_millimetres_or_radians_fed_as_metres_warn_and_the_arms_own_do_not() -> None:
    x, _, _ = arm_steps(0.4)
    assert scale_warning(RobotArm(), x) is None
    message = scale_warning(RobotArm(), x * 1000)
    assert message is not None and "entry 0: 794 vs 0.793" in message and "entry 2: 200 vs 0.2" in message
    joints = np.random.default_rng(1).uniform(-1.3, 1.3, size=(200, 3))  # joint angles of an arm, in rad
    assert "entry 2: 1.28 vs 0.2" in (scale_warning(RobotArm(), joints) or "")


def test_a_b_unlike_the_tasks_warns_with_both_per_second() -> None:
    x, u, x_next = arm_steps(0.4)
    assert dynamics_warning(RobotArm(), x, u, x_next, fps=5.0, task_dt=0.2) is None
    x, u, x_next = arm_steps(0.4 / 6)  # the same robot logged at 30 Hz: the same B per second
    assert dynamics_warning(RobotArm(), x, u, x_next, fps=30.0, task_dt=0.2) is None
    x, u, x_next = arm_steps(0.1)
    message = dynamics_warning(RobotArm(), x, u, x_next, fps=5.0, task_dt=0.2)
    assert message is not None and "[[ 0.5,  0. ,  0. ]" in message and "the task's [[2., 0., 0.]" in message and "(75% apart)" in message
