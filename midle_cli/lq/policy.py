"""The human's LQ policy: Q-value, optimal action and Boltzmann log-likelihood.

The human regulates the error e = x - x_g with internal dynamics e' = A e + B u~, where
u~ = u - c is the command net of a constant offset c (the robot-arm task's motor bias,
c = sign(x - x_g) * w; zero elsewhere). With reward -e'Qe - u~'Ru~ the infinite-horizon
Q-value is

    Q_H(x, u) = -e'Qe - u~'Ru~ - e''P e',    P = DARE(A, B, Q, R),

maximised by u~* = -K e, K = (R + B'PB)^{-1} B'PA. A Boltzmann-rational human with
rationality beta draws u with density proportional to exp(beta Q_H(x, u)); the Gaussian
integral (paper, appendix A) gives a Gaussian with mean u* = c - K e and precision
H = 2 beta (R + B'PB).

All functions broadcast over leading dimensions. A goal must be a fixed point of A
(A x_g = x_g) for e' = A e + B u~ to hold; every task here has A = I or x_g = 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.lq.dare import solve_gain


class LQModel(NamedTuple):
    """One internal model of the human; every field broadcasts over leading dimensions."""

    A: Tensor  # (..., n, n)
    B: Tensor  # (..., n, m)
    Q: Tensor  # (..., n, n)
    R: Tensor  # (..., m, m)
    x_goal: Tensor  # (..., n) the state the human regulates towards
    u_offset: Tensor  # (..., m) c: the command the human adds to cancel a believed bias


class LQSolution(NamedTuple):
    """The DARE solution of an LQModel and the quantities derived from it."""

    P: Tensor  # (..., n, n)
    K: Tensor  # (..., m, n)
    S: Tensor  # (..., m, m) R + B'PB (R symmetrised), the curvature of -Q_H in u


def solve(model: LQModel) -> LQSolution:
    """Solve the model's DARE (batched over its own leading shape) and form K and R + B'PB."""
    return LQSolution(*solve_gain(model.A, model.B, model.Q, model.R))


def _matvec(M: Tensor, v: Tensor) -> Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def optimal_action(model: LQModel, sol: LQSolution, x: Tensor) -> Tensor:
    """u* = c - K (x - x_g): (..., n) states -> (..., m) commands."""
    return model.u_offset - _matvec(sol.K, x - model.x_goal)


def log_likelihood(model: LQModel, sol: LQSolution, x: Tensor, u: Tensor, beta: float) -> Tensor:
    """log P(u | x) of the Boltzmann policy, closed form: (...,).

    log P = 1/2 log det H - m/2 log(2 pi) - 1/2 (u - u*)' H (u - u*),  H = 2 beta (R + B'PB).
    """
    m = u.shape[-1]
    d = u - optimal_action(model, sol, x)  # (..., m)
    H = 2.0 * beta * sol.S
    L = torch.linalg.cholesky(H)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    mahalanobis = (d * _matvec(H, d)).sum(-1)
    return 0.5 * logdet - 0.5 * m * math.log(2.0 * math.pi) - 0.5 * mahalanobis


def sample_action(model: LQModel, sol: LQSolution, x: Tensor, beta: float, z: Tensor) -> Tensor:
    """u ~ N(u*, H^{-1}) with H = 2 beta (R + B'PB), from standard normal noise z: (..., m)."""
    mean = optimal_action(model, sol, x)
    L = torch.linalg.cholesky(2.0 * beta * sol.S)  # H = L L'
    # u = u* + L'^{-1} z has covariance (L L')^{-1} = H^{-1}.
    step = torch.linalg.solve_triangular(L.transpose(-1, -2).expand(*mean.shape[:-1], -1, -1), z.unsqueeze(-1), upper=True)
    return mean + step.squeeze(-1)
