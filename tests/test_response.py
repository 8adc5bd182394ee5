"""The response metric: slope and correlation of predicted against true change of theta over an episode."""

from __future__ import annotations

import numpy as np
import torch
from scipy import stats

from midle_cli.model import Sequences
from midle_cli.model.response import episode_change, response, sequence_response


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
