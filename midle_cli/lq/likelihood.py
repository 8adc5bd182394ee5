"""The LQ Boltzmann log-likelihood solved, evaluated and differentiated in compiled passes.

For each system the DARE gives K and S = R + B'PB; with e = x - x_g and the net command
u~ = u - c, the deviation from the optimal command is d = u~ + K e and

    log P(u | x) = 1/2 log det(2 beta S) - m/2 log(2 pi) - beta d'Sd.

Backward, per system: dlogP/dS = S^{-1}/2 - beta d d', dlogP/dd = -2 beta S d, so
dlogP/dK = (dlogP/dd) e', dlogP/de = K'(dlogP/dd), dlogP/du = dlogP/dd; the gradients of K and
S then go through the DARE's adjoint backward (``kernels.backward_one``) into A, B, Q, R.
One forward call and one backward call of the kernels in ``boltzmann`` do it all, with no
tensor operation per system.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from midle_cli.lq.dare import as_array, failure_error, pool, solve_arrays


def _broadcast(X: Tensor, batch: tuple[int, ...], core: int) -> np.ndarray:
    """X's values broadcast to (N, *core dims) as a C-contiguous float64 array (one layout: one compiled kernel)."""
    shape = tuple(X.shape[X.dim() - core:])
    return np.ascontiguousarray(np.broadcast_to(as_array(X), batch + shape).reshape((-1, *shape)))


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
        from midle_cli.lq import boltzmann  # compiled kernels: numba loads only when a likelihood is needed

        with pool(len(logp)):
            boltzmann.boltzmann_forward(K, S, e, un, float(beta), d, logp)  # type: ignore[call-arg]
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
        from midle_cli.lq import boltzmann

        with pool(len(e)):
            boltzmann.boltzmann_backward(a, b, P, K, S, Acl, e, d, ctx.beta, as_array(g).reshape(-1), gA, gB, gQ, gR, ge, gd)  # type: ignore[call-arg]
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
