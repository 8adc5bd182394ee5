"""The LQ Boltzmann log-likelihood solved, evaluated and differentiated in compiled passes.

For each system the DARE gives K and S = R + B'PB; with e = x - x_g and the net command
u~ = u - c, the deviation from the optimal command is d = u~ + K e and

    log P(u | x) = 1/2 log det(2 beta S) - m/2 log(2 pi) - beta d'Sd.

Backward, per system: dlogP/dS = S^{-1}/2 - beta d d', dlogP/dd = -2 beta S d, so
dlogP/dK = (dlogP/dd) e', dlogP/de = K'(dlogP/dd), dlogP/du = dlogP/dd; the gradients of K and
S then go through the DARE's adjoint backward (``kernels.backward_one``) into A, B, Q, R.
One forward call and one backward call do it all, with no tensor operation per system.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from midle_cli.lq import kernels
from midle_cli.lq.dare import as_array, failure_error, pool, solve_arrays

LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True, error_model="numpy")
def boltzmann_one(K: np.ndarray, S: np.ndarray, e: np.ndarray, un: np.ndarray, beta: float, d: np.ndarray, L: np.ndarray) -> float:
    """log P of one command: d = u~ + K e in place, L the Cholesky factor of S (NaN where S is not positive definite)."""
    m, n = K.shape
    for i in range(m):
        s = un[i]
        for j in range(n):
            s += K[i, j] * e[j]
        d[i] = s
    logdet, quad = 0.0, 0.0
    for j in range(m):
        v = S[j, j]
        for k in range(j):
            v -= L[j, k] * L[j, k]
        if not v > 0.0:
            return math.nan
        L[j, j] = math.sqrt(v)
        logdet += 2.0 * math.log(L[j, j])
        for i in range(j + 1, m):
            w = 0.5 * (S[i, j] + S[j, i])
            for k in range(j):
                w -= L[i, k] * L[j, k]
            L[i, j] = w / L[j, j]
    for i in range(m):
        for j in range(m):
            quad += d[i] * S[i, j] * d[j]
    return 0.5 * (m * math.log(2.0 * beta) + logdet) - 0.5 * m * LOG_2PI - beta * quad


@njit(cache=True, error_model="numpy", parallel=True)
def boltzmann_forward(K: np.ndarray, S: np.ndarray, e: np.ndarray, un: np.ndarray, beta: float, d: np.ndarray,
                      logp: np.ndarray) -> None:
    """Batched log P: K (N, m, n), S (N, m, m), e (N, n), u~ (N, m) -> d (N, m), logp (N,) in place."""
    N, m, n = K.shape
    for c in prange((N + kernels.CHUNK - 1) // kernels.CHUNK):
        L = np.zeros((m, m))
        for i in range(c * kernels.CHUNK, min(N, (c + 1) * kernels.CHUNK)):
            logp[i] = boltzmann_one(K[i], S[i], e[i], un[i], beta, d[i], L)


@njit(cache=True, error_model="numpy", parallel=True)
def boltzmann_backward(A: np.ndarray, B: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray, Acl: np.ndarray, e: np.ndarray,
                       d: np.ndarray, beta: float, g: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray, gR: np.ndarray,
                       ge: np.ndarray, gd: np.ndarray) -> None:
    """Gradients of sum_i g_i log P_i in A, B, Q, R, e = x - x_g and d (= that of u~), in place."""
    N, n, m = B.shape
    for c in prange((N + kernels.CHUNK - 1) // kernels.CHUNK):
        w = (np.empty((m, m + n)), np.empty((m, n)), np.empty((m, m)), np.empty((n, n)), np.empty((n, n)),
             np.empty((n * n, n * n + 1)), np.empty((n, n)), np.empty((n, m)), np.empty((n, n)))
        Mi, gK, gS, gP = np.empty((m, 2 * m)), np.empty((m, n)), np.empty((m, m)), np.zeros((n, n))
        for i in range(c * kernels.CHUNK, min(N, (c + 1) * kernels.CHUNK)):
            for r in range(m):  # S^{-1}
                for k in range(m):
                    Mi[r, k] = S[i, r, k]
                    Mi[r, m + k] = 1.0 if r == k else 0.0
            kernels.gauss_jordan(Mi, m)
            for r in range(m):
                s = 0.0
                for k in range(m):
                    s += S[i, r, k] * d[i, k]
                    gS[r, k] = g[i] * (0.5 * Mi[k, m + r] - beta * d[i, r] * d[i, k])
                gd[i, r] = -2.0 * beta * g[i] * s
            for r in range(m):
                for k in range(n):
                    gK[r, k] = gd[i, r] * e[i, k]
            for k in range(n):
                s = 0.0
                for r in range(m):
                    s += K[i, r, k] * gd[i, r]
                ge[i, k] = s
            kernels.backward_one(A[i], B[i], P[i], K[i], S[i], Acl[i], gP, gK, gS, gA[i], gB[i], gQ[i], gR[i], w)


def _broadcast(X: Tensor, batch: tuple[int, ...], core: int) -> np.ndarray:
    """X's values broadcast to (N, *core dims) as float64, without a copy where X already has that shape."""
    shape = tuple(X.shape[X.dim() - core:])
    return np.broadcast_to(as_array(X), batch + shape).reshape((-1, *shape))


class _LogLikelihood(torch.autograd.Function):
    """log P(u | x) of flat-broadcast LQ models; inputs of any broadcastable batch shapes."""

    @staticmethod
    def forward(ctx: Any, beta: float, A: Tensor, B: Tensor, Q: Tensor, R: Tensor, x_goal: Tensor, u_offset: Tensor, x: Tensor,  # type: ignore[override]
                u: Tensor) -> Tensor:
        inputs = (A, B, Q, R, x_goal, u_offset, x, u)
        cores = (2, 2, 2, 2, 1, 1, 1, 1)
        batch = tuple(torch.broadcast_shapes(*(X.shape[: X.dim() - c] for X, c in zip(inputs, cores))))
        a, b, q, r, xg, c, xs, us = (_broadcast(X, batch, k) for X, k in zip(inputs, cores))
        P, K, S, Acl, status = solve_arrays(a, b, q, r)
        if status.any():
            raise failure_error(torch.from_numpy(status), torch.Size(batch))
        e, un = xs - xg, us - c
        d, logp = np.empty(un.shape), np.empty(un.shape[0])
        with pool(len(logp)):
            boltzmann_forward(K, S, e, un, float(beta), d, logp)  # type: ignore[call-arg]
        ctx.arrays = (a, b, P, K, S, Acl, e, d)
        ctx.beta, ctx.batch, ctx.shapes = float(beta), batch, [X.shape for X in inputs]
        ctx.dtypes = [X.dtype for X in inputs]
        return torch.from_numpy(logp).reshape(batch).to(x.device)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        a, b, P, K, S, Acl, e, d = ctx.arrays
        gA, gB, gQ, gR = (np.empty(X.shape) for X in (a, b, a, S))
        ge, gd = np.empty(e.shape), np.empty(d.shape)
        with pool(len(e)):
            boltzmann_backward(a, b, P, K, S, Acl, e, d, ctx.beta, as_array(g).reshape(-1), gA, gB, gQ, gR, ge, gd)  # type: ignore[call-arg]
        grads = (gA, gB, gQ, gR, -ge, -gd, ge, gd)  # x_goal enters as -e, the offset c as -u~
        out: list[Tensor | None] = [None]
        for need, G, shape, dtype in zip(ctx.needs_input_grad[1:], grads, ctx.shapes, ctx.dtypes):
            full = torch.from_numpy(G).reshape(*ctx.batch, *G.shape[1:])
            out.append(full.sum_to_size(shape).to(dtype=dtype, device=g.device) if need else None)
        return tuple(out)


def boltzmann_log_likelihood(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, x_goal: Tensor, u_offset: Tensor, x: Tensor, u: Tensor,
                             beta: float) -> Tensor:
    """log P(u | x) of the LQ Boltzmann policy, solving each model's DARE on the way: (...,).

    Args:
        A: (..., n, n), B: (..., n, m), Q: (..., n, n), R: (..., m, m) the human's model.
        x_goal: (..., n) regulated-to state; u_offset: (..., m) command offset c.
        x: (..., n) states; u: (..., m) commands; every batch shape broadcasts.
        beta: rationality (> 0).

    Raises:
        DareError: some models have no certified stabilising solution.
    """
    return _LogLikelihood.apply(beta, A, B, Q, R, x_goal, u_offset, x, u)
