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

from midle_cli.lq.kernels import NONFINITE, NOT_STABILISING, OK, PD_TOL, R_NOT_PD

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
def diagonal_one(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
                 Acl: np.ndarray) -> int:
    """One system's full P, K, S, Acl and its status code, or NOT_DIAGONAL (nothing written) where it is not diagonal."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            if i != j and (a[i, j] != 0.0 or b[i, j] != 0.0 or q[i, j] != 0.0 or r[i, j] != 0.0):  # NaN is != 0 too
                return NOT_DIAGONAL
    scale = 1e-300
    for i in range(n):
        if not (math.isfinite(a[i, i]) and math.isfinite(b[i, i]) and math.isfinite(q[i, i]) and math.isfinite(r[i, i])):
            return NONFINITE
        scale = max(scale, abs(r[i, i]))
    for i in range(n):
        if not r[i, i] > PD_TOL * scale:  # the pivot test of the general path's Cholesky, on a diagonal R
            return R_NOT_PD
    P[:, :] = 0.0
    K[:, :] = 0.0
    S[:, :] = 0.0
    Acl[:, :] = 0.0
    stable = True
    for i in range(n):
        ai, bi, ri = a[i, i], b[i, i], r[i, i]
        p = scalar_dare(ai, bi, q[i, i], ri)
        s = ri + bi * bi * p
        P[i, i], S[i, i] = p, s
        K[i, i] = bi * p * ai / s
        Acl[i, i] = ai * ri / s
        stable = stable and math.isfinite(p) and abs(Acl[i, i]) < 1.0
    return OK if stable else NOT_STABILISING


@njit(cache=True, error_model="numpy", parallel=True)
def diagonal_forward(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
                     Acl: np.ndarray, status: np.ndarray) -> None:
    """Batched closed form: (N, n, n) A, B, Q, R -> P, K, S, Acl (N, n, n) and status (N,) in place."""
    for i in prange(a.shape[0]):
        status[i] = diagonal_one(a[i], b[i], q[i], r[i], P[i], K[i], S[i], Acl[i])
