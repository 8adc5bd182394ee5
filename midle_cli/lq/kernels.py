"""Compiled per-system kernels of the DARE: doubling forward and adjoint backward for any small n.

Each kernel loops over a batch of systems in plain scalar code that numba compiles once
(cached on disk), so a 2x2 solve costs its few hundred flops instead of torch's per-operation
overhead. Batches are split into chunks, one scratch set per chunk, spread over the threads.

Forward (per system): symmetrise R and test it by Cholesky; G = B R^{-1} B'; the structured
doubling iteration (Chu, Fan and Lin 2005) on (A_k, G_k, H_k) until H_k settles; one Newton
(Hewer) step, a Stein solve, to remove the rounding doubling accumulates; the gain
K = S^{-1} B'PA with S = R + B'PB; and a certificate of stability of Acl = A - BK: some
power Acl^(2^k) with Frobenius norm below 1.

Backward (per system, shared by every forward path): the upstream gradients of K and S are
carried onto P, A, B and R, then one adjoint Stein equation Y = Acl Y Acl' + sym(dL/dP)
gives dL/dQ = Y, dL/dR += K Y K', dL/dA += 2 P Acl Y, dL/dB -= 2 P Acl Y K'.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit, prange

MAX_ITER = 64
REL_TOL = 1e-6
MAX_SQUARINGS = 40
PD_TOL = 1e-12
CHUNK = 256  # systems per scratch set: enough to amortise the allocation, small enough to balance threads

PARALLEL_MIN = 2048  # smaller batches run serially, on the calling thread

# Status codes: 0 ok, else 1 + index into dare.REASONS.
OK, NONFINITE, R_NOT_PD, NOT_CONVERGED, NOT_STABILISING = 0, 1, 2, 3, 4


class BatchKernel:
    """A batch loop compiled twice from its one source: over numba's threads (prange) and serially.

    A call picks by the batch size (the first argument's rows): below PARALLEL_MIN the serial copy
    runs on the calling thread. Handing even one thread's work to numba's pool costs two thread
    switches a call, which a loaded machine makes slow: in a teach stage on 2 cores at load 17, 68
    solves of 64 systems took 1.8 s in all, median 0.15 ms and up to 0.8 s each, on the pool.
    """

    def __init__(self, fn: Callable[..., None]) -> None:
        self.parallel = njit(cache=True, error_model="numpy", parallel=True)(fn)
        twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
        twin.__qualname__ = f"{fn.__qualname__}_serial"  # numba names its cache file after this: one file per copy
        self.serial = njit(cache=True, error_model="numpy")(twin)
        self.__doc__ = fn.__doc__

    def __call__(self, *args: Any) -> None:
        """Run the copy that fits the batch: (N, ...) arrays as the kernel's source takes them."""
        (self.serial if args[0].shape[0] < PARALLEL_MIN else self.parallel)(*args)


@njit(cache=True, error_model="numpy")
def gauss_jordan(M: np.ndarray, n: int) -> None:
    """In place: M = [W | Y] (n, n + k) becomes [I | W^{-1} Y], by partial pivoting."""
    width = M.shape[1]
    for c in range(n):
        p, best = c, abs(M[c, c])
        for r in range(c + 1, n):
            if abs(M[r, c]) > best:
                p, best = r, abs(M[r, c])
        if p != c:
            for j in range(c, width):
                M[c, j], M[p, j] = M[p, j], M[c, j]
        inv = 1.0 / M[c, c]  # a zero pivot spreads inf/nan into this system alone
        for j in range(c, width):
            M[c, j] *= inv
        for r in range(n):
            f = M[r, c]
            if r != c and f != 0.0:
                for j in range(c, width):
                    M[r, j] -= f * M[c, j]


@njit(cache=True, error_model="numpy")
def matmul(X: np.ndarray, Y: np.ndarray, out: np.ndarray, tx: bool, ty: bool) -> None:
    """out = op(X) op(Y), op the transpose where tx / ty is set."""
    rows, cols = out.shape
    inner = X.shape[0] if tx else X.shape[1]
    for i in range(rows):
        for j in range(cols):
            s = 0.0
            for k in range(inner):
                s += (X[k, i] if tx else X[i, k]) * (Y[j, k] if ty else Y[k, j])
            out[i, j] = s


@njit(cache=True, error_model="numpy")
def all_finite(X: np.ndarray) -> bool:
    """Whether every entry of X is finite."""
    for v in X.ravel():
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True, error_model="numpy")
def stein(F: np.ndarray, S: np.ndarray, X: np.ndarray, M: np.ndarray, transpose: bool) -> None:
    """X = F X F' + S (or X = F' X F + S when transpose), as (I - F (x) F) vec X = vec S."""
    n = F.shape[0]
    for i in range(n):
        for j in range(n):
            row = i * n + j
            for k in range(n):
                for l in range(n):
                    fik = F[k, i] if transpose else F[i, k]
                    fjl = F[l, j] if transpose else F[j, l]
                    M[row, k * n + l] = (1.0 if row == k * n + l else 0.0) - fik * fjl
            M[row, n * n] = S[i, j]
    gauss_jordan(M, n * n)
    for i in range(n):
        for j in range(n):
            X[i, j] = M[i * n + j, n * n]


@njit(cache=True, error_model="numpy")
def gain(A: np.ndarray, B: np.ndarray, Rs: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray, Acl: np.ndarray,
         BtP: np.ndarray, Mk: np.ndarray) -> None:
    """S = R + B'PB, K = S^{-1} B'PA and Acl = A - BK."""
    n, m = B.shape
    matmul(B, P, BtP, True, False)
    for i in range(m):
        for j in range(m):
            s = Rs[i, j]
            for k in range(n):
                s += BtP[i, k] * B[k, j]
            S[i, j] = s
            Mk[i, j] = s
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += BtP[i, k] * A[k, j]
            Mk[i, m + j] = s
    gauss_jordan(Mk, m)
    for i in range(m):
        for j in range(n):
            K[i, j] = Mk[i, m + j]
    for i in range(n):
        for j in range(n):
            s = A[i, j]
            for k in range(m):
                s -= B[i, k] * K[k, j]
            Acl[i, j] = s


@njit(cache=True, error_model="numpy")
def certified_stable(Acl: np.ndarray, M1: np.ndarray, M2: np.ndarray) -> bool:
    """Sound test of spectral radius < 1: some Acl^(2^k) has Frobenius norm < 1 (none past 1e100)."""
    M1[:, :] = Acl
    for _ in range(MAX_SQUARINGS):
        norm = 0.0
        for v in M1.ravel():
            norm += v * v
        norm = math.sqrt(norm)
        if norm < 1.0:
            return True
        if not norm < 1e100:  # diverging, or NaN
            return False
        matmul(M1, M1, M2, False, False)
        M1[:, :] = M2
    return False


@njit(cache=True, error_model="numpy")
def r_cholesky(R: np.ndarray, Rs: np.ndarray, L: np.ndarray) -> bool:
    """Rs = sym(R) and its Cholesky factor L; False unless every pivot exceeds PD_TOL times max |diag|."""
    m = R.shape[0]
    scale = 1e-300
    for i in range(m):
        for j in range(m):
            Rs[i, j] = 0.5 * (R[i, j] + R[j, i])
        scale = max(scale, abs(Rs[i, i]))
    L[:, :] = 0.0
    for j in range(m):
        d = Rs[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > PD_TOL * scale:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, m):
            s = Rs[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return True


@njit(cache=True, error_model="numpy")
def doubling(A: np.ndarray, G: np.ndarray, H: np.ndarray, w: tuple) -> bool:
    """Structured doubling in place on copies A_k, G_k, H_k; True once H_k has settled (H holds P)."""
    n = A.shape[0]
    M, T1, T2, Hn = w[0], w[1], w[2], w[3]
    for _ in range(MAX_ITER):
        for i in range(n):  # M = [I + G H | A | G]
            for j in range(n):
                s = 1.0 if i == j else 0.0
                for k in range(n):
                    s += G[i, k] * H[k, j]
                M[i, j] = s
                M[i, n + j] = A[i, j]
                M[i, 2 * n + j] = G[i, j]
        gauss_jordan(M, n)
        WA, WG = M[:, n:2 * n], M[:, 2 * n:]
        matmul(H, WA, T1, False, False)  # H W^{-1} A
        matmul(A, T1, Hn, True, False)
        change, size = 0.0, 0.0
        for i in range(n):
            for j in range(n):
                Hn[i, j] += H[i, j]
                change += (Hn[i, j] - H[i, j]) ** 2
                size += Hn[i, j] ** 2
        matmul(A, WG, T1, False, False)  # G + A W^{-1} G A'
        matmul(T1, A, T2, False, True)
        G += T2
        matmul(A, WA, T1, False, False)  # A W^{-1} A
        A[:, :] = T1
        H[:, :] = Hn
        if not math.isfinite(size):
            return False
        if math.sqrt(change) <= REL_TOL * math.sqrt(size):
            return True
    return False


@njit(cache=True, error_model="numpy")
def solve_one(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
              Acl: np.ndarray, w: tuple) -> int:
    """One system's stabilising P, K, S = R + B'PB, Acl; returns its status code."""
    n, m = B.shape
    if not (all_finite(A) and all_finite(B) and all_finite(Q) and all_finite(R)):
        return NONFINITE
    Rs, L, Z, Ak, G, H, res, X, Ms, BtP, Mk, M1, M2 = w[4], w[5], w[6], w[7], w[8], w[9], w[10], w[11], w[12], w[13], w[14], w[15], w[16]
    if not r_cholesky(R, Rs, L):
        return R_NOT_PD
    for j in range(n):  # Z = L^{-1} B', so that G = B R^{-1} B' = Z'Z
        for i in range(m):
            s = B[j, i]
            for k in range(i):
                s -= L[i, k] * Z[k, j]
            Z[i, j] = s / L[i, i]
    matmul(Z, Z, G, True, False)
    Ak[:, :] = A
    for i in range(n):
        for j in range(n):
            H[i, j] = 0.5 * (Q[i, j] + Q[j, i])
    settled = doubling(Ak, G, H, w)
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (H[i, j] + H[j, i])
    gain(A, B, Rs, P, K, S, Acl, BtP, Mk)
    # Newton step: X = Acl' X Acl + (Q + K'RK + Acl'PAcl - P)
    matmul(Rs, K, Z, False, False)
    matmul(K, Z, res, True, False)
    matmul(P, Acl, M1, False, False)
    matmul(Acl, M1, M2, True, False)
    for i in range(n):
        for j in range(n):
            res[i, j] += M2[i, j] - P[i, j] + 0.5 * (Q[i, j] + Q[j, i])
    for i in range(n):
        for j in range(i + 1, n):
            res[i, j] = res[j, i] = 0.5 * (res[i, j] + res[j, i])
    stein(Acl, res, X, Ms, True)
    for i in range(n):
        for j in range(n):
            P[i, j] += 0.5 * (X[i, j] + X[j, i])
    gain(A, B, Rs, P, K, S, Acl, BtP, Mk)
    if not all_finite(P) or not certified_stable(Acl, M1, M2):
        return NOT_STABILISING
    return OK if settled else NOT_CONVERGED


@njit(cache=True, error_model="numpy")
def workspace(n: int, m: int) -> tuple:
    """Scratch arrays for one chunk of (n, m) systems."""
    return (np.empty((n, 3 * n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)),
            np.empty((m, m)), np.empty((m, m)), np.empty((m, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)),
            np.empty((n, n)), np.empty((n, n)), np.empty((n * n, n * n + 1)), np.empty((m, n)), np.empty((m, m + n)),
            np.empty((n, n)), np.empty((n, n)))


@BatchKernel
def dare_forward(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
                 Acl: np.ndarray, status: np.ndarray) -> None:
    """Batched doubling solve: (N, n, n), (N, n, m), (N, n, n), (N, m, m) -> P, status and (unless they have no rows) K, S, Acl in place."""
    N, n, m = B.shape
    gains = K.shape[0] > 0
    for c in prange((N + CHUNK - 1) // CHUNK):
        w = workspace(n, m)
        k, s, acl = np.empty((m, n)), np.empty((m, m)), np.empty((n, n))  # where the caller wants P alone
        for i in range(c * CHUNK, min(N, (c + 1) * CHUNK)):
            if gains:
                status[i] = solve_one(A[i], B[i], Q[i], R[i], P[i], K[i], S[i], Acl[i], w)
            else:
                status[i] = solve_one(A[i], B[i], Q[i], R[i], P[i], k, s, acl, w)


@njit(cache=True, error_model="numpy")
def backward_one(A: np.ndarray, B: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray, Acl: np.ndarray, gP: np.ndarray,
                 gK: np.ndarray, gS: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray, gR: np.ndarray, w: tuple) -> None:
    """Gradients in A, B, Q, R of one system from those of P, K and S (module docstring)."""
    n, m = B.shape
    Mk, Z, T, C, Y, Ms, PA, PB, PAY = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7], w[8]
    Mk[:, :m] = S.T  # Z = S^{-T} dL/dK
    Mk[:, m:] = gK
    gauss_jordan(Mk, m)
    Z[:, :] = Mk[:, m:]
    matmul(Z, K, T, False, True)  # T = dL/dS - Z K'
    T[:, :] = gS - T
    matmul(P, A, PA, False, False)
    matmul(P, B, PB, False, False)
    matmul(PB, Z, gA, False, False)
    matmul(PA, Z, gB, False, True)
    for i in range(n):  # dL/dP carried: gP + B Z A' + B T B', symmetrised
        for j in range(n):
            s = gP[i, j]
            for k in range(m):
                for l in range(n):
                    s += B[i, k] * Z[k, l] * A[j, l]
                for l in range(m):
                    s += B[i, k] * T[k, l] * B[j, l]
            C[i, j] = s
    for i in range(n):
        for j in range(i, n):
            C[i, j] = C[j, i] = 0.5 * (C[i, j] + C[j, i])
    stein(Acl, C, Y, Ms, False)
    matmul(P, Acl, PA, False, False)
    matmul(PA, Y, PAY, False, False)
    for i in range(n):
        for j in range(n):
            gA[i, j] += 2.0 * PAY[i, j]
            gQ[i, j] = Y[i, j]
        for j in range(m):
            s = 0.0
            for k in range(m):
                s += PB[i, k] * (T[k, j] + T[j, k])
            for k in range(n):
                s -= 2.0 * PAY[i, k] * K[j, k]
            gB[i, j] += s
    for i in range(m):
        for j in range(m):
            s = 0.5 * (T[i, j] + T[j, i])
            for k in range(n):
                for l in range(n):
                    s += K[i, k] * Y[k, l] * K[j, l]
            gR[i, j] = s


@BatchKernel
def dare_backward(A: np.ndarray, B: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray, Acl: np.ndarray, status: np.ndarray,
                  gP: np.ndarray, gK: np.ndarray, gS: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray,
                  gR: np.ndarray) -> None:
    """Batched backward into gA, gB, gQ, gR (zero for failed systems), in place."""
    N, n, m = B.shape
    for c in prange((N + CHUNK - 1) // CHUNK):
        w = (np.empty((m, m + n)), np.empty((m, n)), np.empty((m, m)), np.empty((n, n)), np.empty((n, n)),
             np.empty((n * n, n * n + 1)), np.empty((n, n)), np.empty((n, m)), np.empty((n, n)))
        for i in range(c * CHUNK, min(N, (c + 1) * CHUNK)):
            if status[i] == OK:
                backward_one(A[i], B[i], P[i], K[i], S[i], Acl[i], gP[i], gK[i], gS[i], gA[i], gB[i], gQ[i], gR[i], w)
            else:
                gA[i] = 0.0
                gB[i] = 0.0
                gQ[i] = 0.0
                gR[i] = 0.0
