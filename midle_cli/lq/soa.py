"""Batches of small dense matrices stored batch-last ("structure of arrays").

A batch of N matrices of size n x m is one tensor of shape (n, m, N). For thousands of 2x2
or 3x3 systems, torch's batched matmul spends its time on per-matrix overhead; in this layout
a product is one broadcast multiply and one sum over long contiguous rows (about 5x faster
than ``torch.bmm`` at N = 20,000, 2x2). All functions are out of place, so autograd can
differentiate through them, but the DARE uses them under ``no_grad`` with its own backward.
"""

from __future__ import annotations

import torch
from torch import Tensor


def to_soa(M: Tensor) -> Tensor:
    """(N, n, m) -> (n, m, N), contiguous."""
    return M.permute(1, 2, 0).contiguous()


def from_soa(M: Tensor) -> Tensor:
    """(n, m, N) -> (N, n, m), contiguous."""
    return M.permute(2, 0, 1).contiguous()


def mm(X: Tensor, Y: Tensor) -> Tensor:
    """Batched product: (n, k, N) @ (k, m, N) -> (n, m, N), as k fused outer-product updates."""
    out = X[:, 0, None, :] * Y[None, 0, :, :]
    for j in range(1, X.shape[1]):
        out = torch.addcmul(out, X[:, j, None, :], Y[None, j, :, :])
    return out


def tr(X: Tensor) -> Tensor:
    """Batched transpose: (n, m, N) -> (m, n, N)."""
    return X.transpose(0, 1)


def eye(n: int, N: int, like: Tensor) -> Tensor:
    """Identity matrices: (n, n, N)."""
    return torch.eye(n, dtype=like.dtype, device=like.device)[:, :, None].expand(n, n, N)


def sym(X: Tensor) -> Tensor:
    """Symmetric part (X + X') / 2 of square matrices."""
    return 0.5 * (X + tr(X))


def frob(X: Tensor) -> Tensor:
    """Frobenius norm of each matrix: (n, m, N) -> (N,)."""
    return X.square().sum((0, 1)).sqrt()


def solve(W: Tensor, Y: Tensor) -> Tensor:
    """Solve W Z = Y for Z by Gauss-Jordan elimination with partial pivoting.

    Args:
        W: (n, n, N) square systems.
        Y: (n, k, N) right-hand sides.

    Returns:
        Z: (n, k, N). Singular systems give inf/nan in their own columns only.
    """
    n = W.shape[0]
    rows = list(torch.cat([W, Y], dim=1).unbind(0))  # n rows of the augmented (n + k, N)
    for c in range(n):
        # Partial pivoting, per system: bring the row (>= c) of largest |entry c| to row c.
        # Pairwise swaps as arithmetic blends stay cheap for small n (argmax, gather and a
        # broadcast torch.where cost several times more at N = 20,000).
        for r in range(c + 1, n):
            swap = (rows[r][c].abs() > rows[c][c].abs()).to(W.dtype)  # (N,) 1.0 where r wins
            delta = swap * (rows[r] - rows[c])
            rows[c], rows[r] = rows[c] + delta, rows[r] - delta
        pivot_row = rows[c] / rows[c][c]
        rows = [pivot_row if r == c else rows[r] - rows[r][c] * pivot_row for r in range(n)]
    return torch.stack(rows)[:, n:, :]


def is_positive_definite(M: Tensor, rel_tol: float = 1e-12) -> Tensor:
    """Whether each symmetric matrix is positive definite, by an unpivoted Cholesky sweep.

    Args:
        M: (m, m, N) symmetric matrices.
        rel_tol: a pivot must exceed rel_tol times the largest diagonal magnitude.

    Returns:
        (N,) bool.
    """
    m = M.shape[0]
    scale = M.diagonal(dim1=0, dim2=1).abs().amax(-1).clamp_min(torch.finfo(M.dtype).tiny)  # (N,)
    ok = torch.isfinite(M).all(0).all(0)
    L = torch.zeros_like(M)
    for j in range(m):
        d = M[j, j] - (L[j, :j] ** 2).sum(0)
        ok = ok & (d > rel_tol * scale)
        ljj = d.clamp_min(torch.finfo(M.dtype).tiny).sqrt()
        col = (M[j + 1 :, j] - (L[j + 1 :, :j] * L[j, :j][None]).sum(1)) / ljj
        L[j, j] = ljj
        L[j + 1 :, j] = col
    return ok
