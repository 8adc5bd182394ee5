"""The core acceptance check: the paper's linear model, fitted to MuJoCo demos, recovers B* and w*."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from midle_cli.learners import Learner, learner_config
from midle_cli.physics import make_dynamics
from midle_cli.rollout import RandomCorrection, Trajectory, rollout
from midle_cli.tasks.robot_arm import RobotArm


def fit_linear_model(traj: Trajectory, form: str = "command") -> tuple[np.ndarray, np.ndarray]:
    """Per-axis least squares of x' - x = B u + B w s: diagonal B (3,) and w (3,).

    s is sign(u) for ``command`` (the weak motor loses torque against the direction it is driven) and
    -sign(x - x_g) for ``goal`` (the linear task's own form); they agree only while the human commands
    towards the goal, and the arm's learner with per-entry steps overshoots and reverses often.
    """
    x, x_next, goal, u = (v.reshape(-1, 3).numpy() for v in (traj.x, traj.x_next, traj.goal, traj.u))
    B, w = np.empty(3), np.empty(3)
    for i in range(3):
        s = np.sign(u[:, i]) if form == "command" else -np.sign(x[:, i] - goal[:, i])
        A = np.stack([u[:, i], s], axis=1)
        (b, c), *_ = np.linalg.lstsq(A, x_next[:, i] - x[:, i], rcond=None)
        B[i], w[i] = b, c / b
    return B, w


def mujoco_demos(condition: str, episodes: int = 20, seed: int = 0) -> Trajectory:
    task = RobotArm(condition=condition, demo_theta0_spread=0.0)  # one prior: commands of the size the arm is checked at
    g = torch.Generator().manual_seed(seed)
    state, theta0 = task.initial(episodes, g, demo=True)
    learner = Learner(task, learner_config(task, task.default_learner))
    robot = RandomCorrection(task, task.assist_scale, g)
    return rollout(task, learner, robot, state, theta0, task.steps, 0.5, g, dynamics=make_dynamics(task, "mujoco", episodes))


B_TOLERANCE, W_TOLERANCE, OTHER_W_MAX = 0.20, 0.20, 0.01
"""What docs/physics.md claims for seeds 0-3 of both defects: |B - B*| < 20% of B*, |w - w*| < 20% of |w*| on the defect's axis, others < 0.01."""
PAGE = Path(__file__).resolve().parents[1] / "docs" / "physics.md"


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow),
                                  pytest.param(3, marks=pytest.mark.slow)])
@pytest.mark.parametrize("condition, axis", [("bias-x", 0), ("bias-y", 1)])
def test_linear_fit_recovers_b_star_and_the_defect_bias(condition: str, axis: int, seed: int) -> None:
    task = RobotArm(condition=condition)
    B, w = fit_linear_model(mujoco_demos(condition, seed=seed))
    assert np.all(np.abs(B - np.asarray(task.B_star)) < B_TOLERANCE * np.asarray(task.B_star)), B
    w_star = np.asarray(task.w_star)
    assert int(np.argmax(np.abs(w))) == axis and np.sign(w[axis]) == np.sign(w_star[axis]) == -1, w
    assert abs(w[axis] - w_star[axis]) < W_TOLERANCE * abs(w_star[axis]), w
    assert np.all(np.abs(np.delete(w, axis)) < OTHER_W_MAX), w


def test_the_docs_claim_the_bounds_and_seeds_that_are_checked() -> None:
    text = " ".join(PAGE.read_text().split())
    claim = (f"for seeds 0–3 of either defect recovers B within {B_TOLERANCE:.0%} of B* and w on the defect's axis within "
             f"{W_TOLERANCE:.0%} of w* = -0.15, other components below {OTHER_W_MAX:g}")
    assert claim in text


def test_fit_on_linear_demos_is_exact() -> None:
    """The same fit on the task's own linear physics returns B* and w* exactly (the check checks itself)."""
    task = RobotArm()
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(5, g, demo=True)
    learner = Learner(task, learner_config(task, task.default_learner))
    traj = rollout(task, learner, RandomCorrection(task, task.assist_scale, g), state, theta0, 20, 0.5, g)
    B, w = fit_linear_model(traj, form="goal")
    assert np.allclose(B, task.B_star) and np.allclose(w, task.w_star, atol=1e-9)
