"""Does f_phi respond to the robot? Its predicted change of theta over an episode against the truth.

On held-out episodes whose robot differs from the training demos', per theta entry j:

    d_hat_j = theta^_{T-1, j} - theta^_{0, j}     (f_phi, from the observed steps)
    d_j     = theta_{T-1, j} - theta_{0, j}       (the simulated learner's true change)

    slope_j = cov(d_hat_j, d_j) / var(d_j)         (least squares of d_hat on d; 1 = right size)
    corr_j  = cov(d_hat_j, d_j) / (std(d_hat_j) std(d_j))

A model that has learnt a time course and not a response predicts the same d_hat under
every robot: its slope and correlation are 0 (taken as 0 where a variance is 0).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.model.sequences import Sequences

MIN_VARIANCE = 1e-12  # below this an episode-to-episode spread is rounding, not signal


class Response(NamedTuple):
    """Per theta entry: slope and correlation of predicted against true change, and the episodes used."""

    slope: tuple[float, ...]
    correlation: tuple[float, ...]
    episodes: int


def episode_change(theta: Tensor, mask: Tensor) -> Tensor:
    """(B, d) theta at each episode's last valid step minus theta at its first, from (B, T, d) and mask (B, T)."""
    last = (mask.sum(1) - 1).clamp_min(0)  # (B,)
    return theta[torch.arange(theta.shape[0]), last] - theta[:, 0]


def response(predicted: Tensor, true: Tensor) -> Response:
    """Slope and correlation per entry of predicted (B, d) against true (B, d) changes."""
    p = predicted.double() - predicted.double().mean(0)
    q = true.double() - true.double().mean(0)
    cov, var_p, var_q = (p * q).mean(0), p.square().mean(0), q.square().mean(0)  # (d,)
    slope = torch.where(var_q > MIN_VARIANCE, cov / var_q.clamp_min(MIN_VARIANCE), torch.zeros_like(cov))
    both = (var_p > MIN_VARIANCE) & (var_q > MIN_VARIANCE)
    corr = torch.where(both, cov / (var_p * var_q).clamp_min(MIN_VARIANCE**2).sqrt(), torch.zeros_like(cov))
    return Response(tuple(slope.tolist()), tuple(corr.tolist()), int(predicted.shape[0]))


def sequence_response(theta_hat: Tensor, seq: Sequences) -> Response:
    """The response of predictions theta_hat (B, T, d) on sequences that carry the true theta."""
    if seq.theta is None:
        nan = tuple(math.nan for _ in range(theta_hat.shape[-1]))
        return Response(nan, nan, seq.episodes)
    return response(episode_change(theta_hat, seq.mask), episode_change(seq.theta, seq.mask))
