"""Compile every DARE and likelihood kernel once, so that numba's disk cache holds them (``make setup`` runs it).

Run as ``python -m midle_cli.lq.warmup``: it solves a few tiny systems on each forward path
and differentiates them, which is all the first real solve would otherwise compile.
"""

from __future__ import annotations

import itertools

import torch

from midle_cli.lq.dare import solve_gain
from midle_cli.lq.kernels import PARALLEL_MIN
from midle_cli.lq.likelihood import boltzmann_log_likelihood


def compile_kernels() -> None:
    """Solve, evaluate and differentiate one batch per forward path (diagonal, pair, doubling), small and large.

    A small batch runs each kernel's serial copy, one of PARALLEL_MIN systems its threaded copy.
    """
    f64 = torch.float64
    for (n, m, diagonal), N in itertools.product(((3, 3, True), (2, 1, False), (3, 2, False)), (2, PARALLEL_MIN)):
        A = torch.eye(n, dtype=f64) if diagonal else torch.eye(n, dtype=f64) + 0.1 * torch.ones(n, n, dtype=f64)
        B = torch.eye(n, m, dtype=f64) + (0.0 if diagonal else 0.5)
        Q, R = torch.eye(n, dtype=f64), torch.eye(m, dtype=f64)
        a, b, q, r = (X.expand(N, *X.shape).clone().requires_grad_(True) for X in (A, B, Q, R))
        P, K, S = solve_gain(a, b, q, r)
        (P.sum() + K.sum() + S.sum()).backward()
        x, u = torch.ones(N, n, dtype=f64), torch.ones(N, m, dtype=f64)
        boltzmann_log_likelihood(a, b, q, r, torch.zeros(N, n, dtype=f64), torch.zeros(N, m, dtype=f64), x, u, 1.0).sum().backward()


if __name__ == "__main__":
    compile_kernels()
