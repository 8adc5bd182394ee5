"""The response metric: slope and correlation of predicted against true change of theta over an episode."""

from __future__ import annotations

import numpy as np
import torch
from scipy import stats

from midle_cli.corrections import heldout_episodes, other_robot
from midle_cli.learners import learner_config
from midle_cli.model import ModelConfig, Sequences, score
from midle_cli.model.forms.transformer import TransformerForm
from midle_cli.model.response import episode_change, response, sequence_response
from midle_cli.tasks.goal_influence import GoalInfluence
from midle_cli.tasks.robot_arm import RobotArm


def test_slope_and_correlation_match_scipy() -> None:
    rng = np.random.default_rng(0)
    true = rng.normal(size=(200, 3))
    predicted = 0.7 * true + rng.normal(scale=[0.1, 0.5, 2.0], size=(200, 3))
    r = response(torch.from_numpy(predicted), torch.from_numpy(true))
    for j in range(3):
        fit = stats.linregress(true[:, j], predicted[:, j])
        assert np.isclose(r.slope[j], fit.slope) and np.isclose(r.correlation[j], stats.pearsonr(true[:, j], predicted[:, j])[0])
    assert r.episodes == 200


def test_a_prediction_that_ignores_the_episode_scores_zero() -> None:
    true = torch.randn(50, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    r = response(torch.full((50, 2), -0.021, dtype=torch.float64), true)
    assert np.allclose(r.slope, 0.0, atol=1e-12) and r.correlation == (0.0, 0.0)


def test_episode_change_takes_each_episodes_last_valid_step() -> None:
    theta = torch.arange(12, dtype=torch.float64).reshape(2, 3, 2)  # (B, T, d)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    assert episode_change(theta, mask).tolist() == [[4.0, 4.0], [2.0, 2.0]]


def test_sequence_response_of_the_truth_itself_is_one() -> None:
    theta = torch.cumsum(torch.randn(30, 8, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64), 1)
    zeros = torch.zeros(30, 8, 3, dtype=torch.float64)
    seq = Sequences(zeros, zeros, zeros, zeros, torch.ones(30, 8, dtype=torch.bool), theta)
    r = sequence_response(theta, seq)
    assert np.allclose(r.slope, 1.0) and np.allclose(r.correlation, 1.0)
    assert all(np.isnan(v) for v in sequence_response(theta, seq._replace(theta=None)).slope)


class TimeCourse(TransformerForm):
    """A stub f_phi that has learnt a time course and ignores what the robot does: theta^_t = theta_0 - 0.002 t."""

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        B, T, _ = steps.shape
        start = torch.tensor([0.7, 0.7, 0.0, 0.0], dtype=torch.float64)
        return (start - 0.002 * torch.arange(T + 1, dtype=torch.float64)[:, None]).expand(B, T + 1, 4)


def heldout_sequences(task: RobotArm, robot: str, episodes: int) -> Sequences:
    traj = heldout_episodes(task, learner_config(task, None), robot, episodes, 0.5, seed=0)
    return Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(traj.x.shape[:2], dtype=torch.bool), traj.theta)


def test_a_model_that_ignores_the_robot_scores_about_zero_on_heldout_episodes() -> None:
    task = RobotArm(steps=20)
    seq = heldout_sequences(task, "switching", 40)
    layout = task.layout
    stub = TimeCourse(ModelConfig(task.n, task.m, layout.low, layout.high))
    with torch.no_grad():
        r = sequence_response(score(stub, task, seq).theta, seq)
    assert np.allclose(r.slope, 0.0, atol=1e-9) and np.allclose(r.correlation, 0.0, atol=1e-9)
    truth = sequence_response(seq.theta, seq)  # the same held-out set read by a perfect tracker
    assert np.allclose(truth.slope, 1.0) and np.allclose(truth.correlation, 1.0)
    true_change = episode_change(seq.theta, seq.mask)
    assert (true_change.std(0) > 1e-3).all()  # the robot moved every entry differently across episodes


def test_heldout_episodes_share_one_prior_and_differ_from_the_demos_stream() -> None:
    task = RobotArm(steps=6)
    seq = heldout_sequences(task, "switching", 5)
    assert torch.equal(seq.theta[:, 0], torch.tensor([task.theta_0] * 5, dtype=torch.float64))
    again = heldout_sequences(task, "switching", 5)
    assert torch.equal(seq.x, again.x)
    assert other_robot("structured") == "switching" and other_robot("switching") == "structured" and other_robot("noise") == "switching"


def test_a_beliefs_implied_probability_is_appended() -> None:
    layout = GoalInfluence().layout
    names, full = layout.with_implied(torch.tensor([[0.2, 0.5]], dtype=torch.float64))
    assert names == ("b_tray1", "b_tray2", "b_tray3") and torch.allclose(full, torch.tensor([[0.2, 0.5, 0.3]], dtype=torch.float64))
    assert RobotArm().layout.with_implied(torch.zeros(1, 4))[0] == RobotArm().layout.names
