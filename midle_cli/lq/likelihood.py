"""The LQ Boltzmann log-likelihood solved, evaluated and differentiated in compiled passes.

For each system the DARE gives K and S = R + B'PB; with e = x - x_g and the net command
u~ = u - c, the deviation from the optimal command is d = u~ + K e and

    log P(u | x) = 1/2 log det(2 beta S) - m/2 log(2 pi) - beta d'Sd.

Backward, per system: dlogP/dS = S^{-1}/2 - beta d d', dlogP/dd = -2 beta S d, so
dlogP/dK = (dlogP/dd) e', dlogP/de = K'(dlogP/dd), dlogP/du = dlogP/dd; the gradients of K and
S then go through the DARE's adjoint backward (``kernels.backward_one``) into A, B, Q, R.
Diagonal and 2-state 1-input models take one kernel of ``fused`` that solves, evaluates and
differentiates each system in one pass (the backward only scales its result); other models
one forward call and one backward call of the kernels in ``boltzmann``; none does a tensor
operation per system.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from midle_cli.lq.dare import as_array, failure_error, pool, solve_arrays

CORES = (2, 2, 2, 2, 1, 1, 1, 1)  # trailing (core) dimensions of A, B, Q, R, x_goal, u_offset, x, u


def _broadcast(X: Tensor, batch: tuple[int, ...], core: int) -> np.ndarray:
    """X's values broadcast to (N, *core dims) as a C-contiguous float64 array (one layout: one compiled kernel)."""
    a = as_array(X)
    shape = a.shape[a.ndim - core:]
    if a.shape != batch + shape:  # a copy only where the batch really broadcasts (the task's constant A, Q, R)
        a = np.ascontiguousarray(np.broadcast_to(a, batch + shape))
    return a.reshape((-1, *shape))


def _fused(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, e: np.ndarray, un: np.ndarray, beta: float,
           grads: bool) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]] | None:
    """log P, status and (with ``grads``) the per-system gradients by the fused kernel of the batch's structure; None for other systems."""
    from midle_cli.lq import closed_form, fused  # compiled kernels: numba loads only when a likelihood is needed

    N, n, m = b.shape
    if n != m and (n, m) != (2, 1):
        return None
    rows = N if grads else 0
    logp, status = np.empty(N), np.empty(N, dtype=np.int64)
    out = tuple(np.empty((rows, *X.shape[1:])) for X in (a, b, q, r, e, un))  # gA, gB, gQ, gR, ge, gd
    with pool(N):
        if n == m:
            fused.diagonal_loglik(a, b, q, r, e, un, beta, logp, status, *out)  # type: ignore[call-arg]
            if (status == closed_form.NOT_DIAGONAL).any():
                return None
        else:
            fused.pair_loglik(a, b, q, r, e, un, beta, logp, status, *out)  # type: ignore[call-arg]
    return logp, status, out


def _general(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, e: np.ndarray, un: np.ndarray,
             beta: float) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """log P, status and what the general backward needs (P, K, S, Acl, d), by the DARE kernels and ``boltzmann``."""
    from midle_cli.lq import boltzmann

    P, K, S, Acl, status = solve_arrays(a, b, q, r)
    d, logp = np.empty(un.shape), np.empty(un.shape[0])
    if not status.any():
        with pool(len(logp)):
            boltzmann.boltzmann_forward(K, S, e, un, beta, d, logp)  # type: ignore[call-arg]
    return logp, status, (P, K, S, Acl, d)


class _LogLikelihood(torch.autograd.Function):
    """log P(u | x) of flat-broadcast LQ models; inputs of any broadcastable batch shapes."""

    @staticmethod
    def forward(ctx: Any, beta: float, fused: bool, A: Tensor, B: Tensor, Q: Tensor, R: Tensor, x_goal: Tensor,  # type: ignore[override]
                u_offset: Tensor, x: Tensor, u: Tensor) -> Tensor:
        inputs = (A, B, Q, R, x_goal, u_offset, x, u)
        batch = np.broadcast_shapes(*(tuple(X.shape[: X.dim() - c]) for X, c in zip(inputs, CORES)))  # torch's costs 60 us a call
        a, b, q, r, xg, c, xs, us = (_broadcast(X, batch, k) for X, k in zip(inputs, CORES))
        e, un = xs - xg, us - c
        grads = any(ctx.needs_input_grad[2:])
        done = _fused(a, b, q, r, e, un, float(beta), grads) if fused else None
        ctx.fused = done is not None
        logp, status, saved = done if done is not None else _general(a, b, q, r, e, un, float(beta))
        if status.any():
            raise failure_error(torch.from_numpy(status), torch.Size(batch))
        ctx.arrays = saved if ctx.fused else (a, b, *saved[:4], e, saved[4])
        ctx.beta, ctx.batch, ctx.shapes = float(beta), batch, [X.shape for X in inputs]
        ctx.dtypes = [X.dtype for X in inputs]
        return torch.from_numpy(logp).reshape(batch).to(x.device)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        gg = as_array(g).reshape(-1)
        needs = ctx.needs_input_grad[2:]
        if ctx.fused:  # the kernel gave each system's gradient of its own log P: scale by the upstream one, where asked
            want = (needs[0], needs[1], needs[2], needs[3], needs[4] or needs[6], needs[5] or needs[7])
            gA, gB, gQ, gR, ge, gd = (G * gg.reshape(-1, *(1,) * (G.ndim - 1)) if w else G for G, w in zip(ctx.arrays, want))
        else:
            from midle_cli.lq import boltzmann

            a, b, P, K, S, Acl, e, d = ctx.arrays
            gA, gB, gQ, gR = (np.empty(X.shape) for X in (a, b, a, S))
            ge, gd = np.empty(e.shape), np.empty(d.shape)
            with pool(len(e)):
                boltzmann.boltzmann_backward(a, b, P, K, S, Acl, e, d, ctx.beta, gg, gA, gB, gQ, gR, ge, gd)  # type: ignore[call-arg]
        grads = (gA, gB, gQ, gR, -ge, -gd, ge, gd)  # x_goal enters as -e, the offset c as -u~
        out: list[Tensor | None] = [None, None]
        for need, G, shape, dtype in zip(needs, grads, ctx.shapes, ctx.dtypes):
            if not need:
                out.append(None)
                continue
            full = torch.from_numpy(G).reshape(*ctx.batch, *G.shape[1:])
            out.append((full if full.shape == shape else full.sum_to_size(shape)).to(dtype=dtype, device=g.device))
        return tuple(out)


def boltzmann_log_likelihood(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, x_goal: Tensor, u_offset: Tensor, x: Tensor, u: Tensor,
                             beta: float, *, fused: bool = True) -> Tensor:
    """log P(u | x) of the LQ Boltzmann policy, solving each model's DARE on the way: (...,).

    Args:
        A: (..., n, n), B: (..., n, m), Q: (..., n, n), R: (..., m, m) the human's model.
        x_goal: (..., n) regulated-to state; u_offset: (..., m) command offset c.
        x: (..., n) states; u: (..., m) commands; every batch shape broadcasts.
        beta: rationality (> 0).
        fused: diagonal and 2-state 1-input models go through one kernel that also gives the
            gradient (False: the general kernels, for tests that compare the two).

    Raises:
        DareError: some models have no certified stabilising solution.
    """
    return _LogLikelihood.apply(beta, fused, A, B, Q, R, x_goal, u_offset, x, u)


def scaled_boltzmann_log_likelihood(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, x_goal: Tensor, u_offset: Tensor, x: Tensor,
                                    u: Tensor, beta: float, scale: Tensor) -> Tensor:
    """log P(u | x) of the LQ Boltzmann policy at rationality beta * scale, a scale per sample: (...,).

    The deviation d = (u - c) + K (x - x_g) is linear in (x, x_g, u, c), so multiplying all four
    by sqrt(s) multiplies d by sqrt(s) and the quadratic term by s, while the log-determinant
    grows by (m/2) log s: log P_{beta s}(u | x) = log P_beta(sqrt(s) u | sqrt(s) x) + (m/2) log s,
    with one call of the kernels and gradients in s through the same backward.

    Args:
        A, B, Q, R, x_goal, u_offset, x, u: as in ``boltzmann_log_likelihood``.
        beta: rationality (> 0).
        scale: (...,) share of beta per sample (> 0), broadcasting with the batch shape.
    """
    root = scale.sqrt()[..., None]  # (..., 1)
    m = u.shape[-1]
    logp = boltzmann_log_likelihood(A, B, Q, R, root * x_goal, root * u_offset, root * x, root * u, beta)
    return logp + 0.5 * m * scale.log()
