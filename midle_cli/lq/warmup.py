"""Compile every DARE and likelihood kernel once, so that numba's disk cache holds them (``make setup`` runs it).

Run as ``python -m midle_cli.lq.warmup``: it solves a few tiny systems on each forward path
and differentiates them, which is all the first real solve would otherwise compile.
"""

from __future__ import annotations

import torch

from midle_cli.lq.dare import solve_gain
from midle_cli.lq.likelihood import boltzmann_log_likelihood


def compile_kernels() -> None:
    """Solve, evaluate and differentiate one batch per forward path (diagonal, pair, doubling)."""
    f64 = torch.float64
    for n, m, diagonal in ((3, 3, True), (2, 1, False), (3, 2, False)):
        A = torch.eye(n, dtype=f64) if diagonal else torch.eye(n, dtype=f64) + 0.1 * torch.ones(n, n, dtype=f64)
        B = torch.eye(n, m, dtype=f64) + (0.0 if diagonal else 0.5)
        Q, R = torch.eye(n, dtype=f64), torch.eye(m, dtype=f64)
        a, b, q, r = (X.expand(2, *X.shape).clone().requires_grad_(True) for X in (A, B, Q, R))
        P, K, S = solve_gain(a, b, q, r)
        (P.sum() + K.sum() + S.sum()).backward()
        x, u = torch.ones(2, n, dtype=f64), torch.ones(2, m, dtype=f64)
        boltzmann_log_likelihood(a, b, q, r, torch.zeros(2, n, dtype=f64), torch.zeros(2, m, dtype=f64), x, u, 1.0).sum().backward()


if __name__ == "__main__":
    compile_kernels()
