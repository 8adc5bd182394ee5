"""The LQ Boltzmann policy: closed form against Q-values, normalisation, gradients, sampling."""

from __future__ import annotations

import math

import torch

from midle_cli import lq
from midle_cli.lq import LQModel

f64 = torch.float64


def model(batch: int = 3, seed: int = 0) -> LQModel:
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(2, dtype=f64) + 0.1 * torch.randn(batch, 2, 2, generator=g, dtype=f64)
    B = torch.randn(batch, 2, 1, generator=g, dtype=f64)
    Q = torch.diag_embed(torch.rand(batch, 2, generator=g, dtype=f64) + 0.5)
    R = torch.rand(batch, 1, 1, generator=g, dtype=f64) + 0.5
    return LQModel(A, B, Q, R, torch.zeros(batch, 2, dtype=f64), 0.1 * torch.randn(batch, 1, generator=g, dtype=f64))


def q_value(model: LQModel, sol, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Q_H(x, u) = -e'Qe - u~'Ru~ - e''Pe' under the model's own dynamics: (...,)."""
    mv = lambda M, v: (M @ v.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    e, u_net = x - model.x_goal, u - model.u_offset
    e_next = mv(model.A, e) + mv(model.B, u_net)
    quad = lambda M, v: (v * mv(M, v)).sum(-1)  # noqa: E731
    return -quad(model.Q, e) - quad(model.R, u_net) - quad(sol.P, e_next)


def test_log_likelihood_equals_the_q_value_form() -> None:
    # log P = 1/2 log det H - m/2 log 2 pi + beta (Q_H(x, u) - Q_H(x, u*))   (paper, section 4.2)
    m, beta = model(), 7.0
    sol = lq.solve(m)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 2, generator=g, dtype=f64)
    u = torch.randn(3, 1, generator=g, dtype=f64)
    u_star = lq.optimal_action(m, sol, x)
    H = 2 * beta * sol.S
    expected = 0.5 * torch.logdet(H) - 0.5 * math.log(2 * math.pi) + beta * (q_value(m, sol, x, u) - q_value(m, sol, x, u_star))
    assert torch.allclose(lq.log_likelihood(m, sol, x, u, beta), expected, rtol=1e-12, atol=1e-12)


def test_density_integrates_to_one() -> None:
    m, beta = model(batch=1), 3.0
    sol = lq.solve(m)
    x = torch.tensor([[0.7, -0.4]], dtype=f64)
    centre = float(lq.optimal_action(m, sol, x))
    grid = torch.linspace(centre - 5, centre + 5, 20001, dtype=f64)[:, None]
    p = lq.log_likelihood(m, sol, x.expand(len(grid), -1), grid, beta).exp()
    assert abs(float(torch.trapezoid(p, grid[:, 0])) - 1.0) < 1e-8


def test_optimal_action_maximises_the_q_value() -> None:
    m = model()
    sol = lq.solve(m)
    x = torch.tensor([[0.3, 0.2], [-1.0, 0.5], [2.0, 0.0]], dtype=f64)
    u = lq.optimal_action(m, sol, x).requires_grad_(True)
    (grad,) = torch.autograd.grad(q_value(m, sol, x, u).sum(), u)
    assert grad.abs().max() < 1e-10


def test_gain_is_the_riccati_gain() -> None:
    m = model(batch=1)
    sol = lq.solve(m)
    A, B, R, P = m.A[0], m.B[0], m.R[0], sol.P[0]
    assert torch.allclose(sol.K[0], torch.linalg.inv(R + B.T @ P @ B) @ B.T @ P @ A, rtol=1e-12)


def test_log_likelihood_gradcheck_in_A_B_Q_R() -> None:
    base = model(batch=2, seed=3)
    x = torch.tensor([[0.5, -0.2], [1.0, 0.3]], dtype=f64)
    u = torch.tensor([[0.1], [-0.4]], dtype=f64)

    def loglik(A, B, Q, R):
        mm = LQModel(A, B, Q, R, base.x_goal, base.u_offset)
        return lq.log_likelihood(mm, lq.solve(mm), x, u, 4.0)

    inputs = tuple(t.clone().requires_grad_(True) for t in (base.A, base.B, base.Q, base.R))
    assert torch.autograd.gradcheck(loglik, inputs, eps=1e-6, atol=1e-5)


def test_samples_have_the_policy_mean_and_covariance() -> None:
    m, beta = model(batch=1, seed=4), 2.0
    sol = lq.solve(m)
    x = torch.tensor([[0.4, 0.1]], dtype=f64).expand(200_000, -1)
    u = lq.sample_action(m, sol, x, beta, torch.randn(200_000, 1, generator=torch.Generator().manual_seed(0), dtype=f64))
    mean = lq.optimal_action(m, sol, x[:1])
    var = 1.0 / (2 * beta * sol.S[0, 0, 0])
    assert abs(float(u.mean()) - float(mean)) < 4 * math.sqrt(var / 200_000)
    assert abs(float(u.var()) / float(var) - 1) < 0.02
