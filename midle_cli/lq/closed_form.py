"""Closed-form DARE for diagonal systems: n decoupled scalar Riccati equations per system.

With A = diag(a), B = diag(b), Q = diag(q), R = diag(r) each coordinate solves
p = a^2 p r / (r + b^2 p) + q, i.e. b^2 p^2 + c p - q r = 0 with c = r (1 - a^2) - q b^2.
The stabilising solution is the larger root, written without cancellation:
p = 2 q r / (c + sqrt(D)) when c > 0, else (sqrt(D) - c) / (2 b^2), D = c^2 + 4 b^2 q r.
Its closed loop a - b k = a r / (r + b^2 p) is stable exactly when |a r / (r + b^2 p)| < 1,
a certificate that needs no squaring. Unlike doubling, this also finds the stabilising P of
q = 0 with |a| > 1 (p = r (a^2 - 1) / b^2).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from midle_cli.lq.kernels import NONFINITE, NOT_STABILISING, OK, PD_TOL, R_NOT_PD, BatchKernel

NOT_DIAGONAL = -1  # a status of the closed form alone: the system is for another path


@njit(cache=True, error_model="numpy")
def is_diagonal(X: np.ndarray) -> bool:
    """Whether every matrix of an (N, k, k) batch is diagonal (a NaN off the diagonal says no)."""
    N, k, _ = X.shape
    for s in range(N):
        for i in range(k):
            for j in range(k):
                if i != j and X[s, i, j] != 0.0:
                    return False
    return True


@njit(cache=True, error_model="numpy")
def scalar_dare(a: float, b: float, q: float, r: float) -> float:
    """The larger root p of b^2 p^2 + (r (1 - a^2) - q b^2) p - q r = 0 (NaN where none is real)."""
    c = r * (1.0 - a * a) - q * b * b
    D = c * c + 4.0 * b * b * q * r
    if D < 0.0:
        return math.nan
    root = math.sqrt(D)
    return 2.0 * q * r / (c + root) if c > 0.0 else (root - c) / (2.0 * b * b)


@njit(cache=True, error_model="numpy")
def diagonal_one(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, s: int, n: int, P: np.ndarray, K: np.ndarray,
                 S: np.ndarray, Acl: np.ndarray, o: int) -> int:
    """System s of flat (N, n*n) batches: its status, P into row o (and K, S, Acl where they have rows); NOT_DIAGONAL writes nothing."""
    nn = n * n
    for k in range(nn):
        if k % (n + 1) != 0 and (a[s, k] != 0.0 or b[s, k] != 0.0 or q[s, k] != 0.0 or r[s, k] != 0.0):  # NaN is != 0 too
            return NOT_DIAGONAL
    scale = 1e-300
    for k in range(0, nn, n + 1):
        if not (math.isfinite(a[s, k]) and math.isfinite(b[s, k]) and math.isfinite(q[s, k]) and math.isfinite(r[s, k])):
            return NONFINITE
        scale = max(scale, abs(r[s, k]))
    for k in range(0, nn, n + 1):
        if not r[s, k] > PD_TOL * scale:  # the pivot test of the general path's Cholesky, on a diagonal R
            return R_NOT_PD
    gains = K.shape[0] > 0
    for k in range(nn):
        P[o, k] = 0.0
        if gains:
            K[o, k], S[o, k], Acl[o, k] = 0.0, 0.0, 0.0
    stable = True
    for k in range(0, nn, n + 1):
        ak, bk, rk = a[s, k], b[s, k], r[s, k]
        p = scalar_dare(ak, bk, q[s, k], rk)
        sk = rk + bk * bk * p
        P[o, k] = p
        closed = ak * rk / sk  # a - b k
        if gains:
            K[o, k], S[o, k], Acl[o, k] = bk * p * ak / sk, sk, closed
        stable = stable and math.isfinite(p) and abs(closed) < 1.0
    return OK if stable else NOT_STABILISING


@BatchKernel
def diagonal_forward(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
                     Acl: np.ndarray, status: np.ndarray) -> None:
    """Batched closed form: (N, n, n) A, B, Q, R -> P and status (N,) in place, and K, S, Acl unless they have no rows.

    One flat pass over contiguous rows, no per-system views: the work per system is a few
    dozen flops, so memory traffic and loop overhead are the cost.
    """
    N, n, _ = a.shape
    nn = n * n
    af, bf, qf, rf, Pf = a.reshape(N, nn), b.reshape(N, nn), q.reshape(N, nn), r.reshape(N, nn), P.reshape(N, nn)
    rows = K.shape[0]
    Kf, Sf, Cf = K.reshape(rows, nn), S.reshape(rows, nn), Acl.reshape(rows, nn)
    for s in prange(N):
        status[s] = diagonal_one(af, bf, qf, rf, s, n, Pf, Kf, Sf, Cf, s)
