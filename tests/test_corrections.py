"""The demos' structured robot: its weights, its basis per task, and the coverage of theta it buys."""

from __future__ import annotations

import torch

from midle_cli.corrections import DEMO_ROBOTS, StructuredCorrection, correction_weights, demo_robot
from midle_cli.draws import Draws
from midle_cli.learners import Learner, learner_config
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import TASKS
from midle_cli.tasks.goal_influence import GoalInfluence
from midle_cli.tasks.robot_arm import RobotArm


def start(task, episodes: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    state, theta0 = task.initial(episodes, g, demo=True)
    return g, state, theta0


def test_weights_hold_or_ramp_linearly_between_two_draws() -> None:
    task = RobotArm()
    g, state, _ = start(task, 400)
    robot = StructuredCorrection(task, state, task.steps, g)
    first, last, mid = robot.weights(0), robot.weights(task.steps - 1), robot.weights((task.steps - 1) // 2)
    assert torch.equal(first, robot.c_start) and torch.allclose(last, robot.c_end)
    w = ((task.steps - 1) // 2) / (task.steps - 1)
    assert torch.allclose(mid, (1 - w) * robot.c_start + w * robot.c_end)
    held = (robot.c_start == robot.c_end).all(1).double().mean()
    assert 0.4 < float(held) < 0.6  # half the episodes hold one draw
    assert robot.c_start.abs().max() <= 1.0 and robot.c_start.min() < -0.9 and robot.c_start.max() > 0.9


def test_switching_robot_redraws_every_quarter_and_adds_no_noise() -> None:
    task = RobotArm()
    g, state, _ = start(task, 5)
    robot = StructuredCorrection(task, state, 80, g, switching=True)
    assert torch.equal(robot.weights(0), robot.weights(19)) and not torch.equal(robot.weights(19), robot.weights(20))
    u_h = 0.01 * torch.ones(5, 3, dtype=torch.float64)
    expected = (robot.weights(3)[:, :, None] * task.correction_basis(state, u_h)).sum(1).clamp(-task.action_bound, task.action_bound)
    assert torch.equal(robot.act(3, state, u_h, torch.zeros(5, 4)), expected)


def test_arm_command_scaling_changes_the_apparent_responsiveness_by_one_plus_alpha_k() -> None:
    task = RobotArm(assist_scale=0.0)
    g, state, _ = start(task, 3)
    robot = StructuredCorrection(task, state, task.steps, g)
    robot.c_start = robot.c_end = torch.tensor([[0.5, 0.0, 0.0, 0.0]] * 3, dtype=torch.float64)  # k = 0.5 * demo_gain on x
    u_h = torch.tensor([[0.05, 0.02, 0.01]] * 3, dtype=torch.float64)
    a = robot.act(0, state, u_h, torch.zeros(3, 4))
    k = 0.5 * task.demo_gain
    assert torch.allclose(u_h + 0.5 * a, u_h * torch.tensor([1 + 0.5 * k, 1.0, 1.0], dtype=torch.float64))


def test_arm_bias_terms_push_against_the_goal_error_at_the_bound() -> None:
    task = RobotArm(assist_scale=0.0)
    state = task.initial(2, torch.Generator().manual_seed(1), demo=True)[0]
    basis = task.correction_basis(state, torch.zeros(2, 3, dtype=torch.float64))
    side = torch.sign(state.x - state.goal)
    assert torch.equal(basis[:, 2, 0], task.action_bound * side[:, 0]) and torch.equal(basis[:, 3, 1], task.action_bound * side[:, 1])
    assert (basis[:, 2, 1:] == 0).all() and (basis[:, 3, [0, 2]] == 0).all()


def test_goal_influence_pushes_towards_one_tray_at_a_random_strength() -> None:
    task = GoalInfluence()
    draws = Draws.shared(3)
    weights = correction_weights(task, 600, 3, draws)
    assert ((weights > 0).sum(1) == 1).all() and weights.max() <= 1.0
    picked = (weights > 0).double().mean(0)
    assert (picked - 1 / 3).abs().max() < 0.07
    state = task.initial(4, torch.Generator().manual_seed(0), demo=True)[0]
    basis = task.correction_basis(state, torch.zeros(4, 3, dtype=torch.float64))
    to_tray = torch.tensor(task.trays, dtype=torch.float64)[None] - state.x[:, None]
    assert torch.allclose(basis.norm(dim=-1), torch.full((4, 3), task.action_bound, dtype=torch.float64))
    assert torch.allclose((basis * to_tray).sum(-1), task.action_bound * to_tray.norm(dim=-1))


def test_corrections_stay_within_the_bound_for_every_task() -> None:
    for cls in TASKS.values():
        task = cls()
        g, state, theta0 = start(task, 8)
        for name in DEMO_ROBOTS:
            traj = rollout(task, Learner(task, learner_config(task, None)), demo_robot(name, task, state, g), state, theta0, 4, 0.5, g)
            assert (traj.u_r - traj.u_h).abs().max() <= task.action_bound + 1e-12, (task.name, name)


def test_the_noise_robot_is_the_white_noise_of_before() -> None:
    task = RobotArm()
    g, state, _ = start(task, 4)
    assert isinstance(demo_robot("noise", task, state, g), RandomCorrection)


def test_structured_demos_spread_the_change_of_theta_far_wider_than_noise() -> None:
    """On goal influence the white-noise demos move every belief the same way; structured ones move b_3 both ways."""
    task = GoalInfluence(demo_theta0_spread=0.0)
    changes = {}
    for name in ("noise", "structured"):
        g, state, theta0 = start(task, 30)
        traj = rollout(task, Learner(task, learner_config(task, None)), demo_robot(name, task, state, g), state, theta0, 20, 0.5, g)
        b3 = 1.0 - traj.theta.sum(-1)  # (E, T)
        changes[name] = b3[:, -1] - b3[:, 0]
    assert changes["noise"].max() < 0.0  # white noise never raises b_3: every belief drifts to tray 1
    assert int((changes["structured"] > 0.15).sum()) >= 2
