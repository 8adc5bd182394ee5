"""Compiled kernels of the LQ Boltzmann log-likelihood and its backward (see ``likelihood``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from midle_cli.lq import kernels
from midle_cli.lq.kernels import BatchKernel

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


@BatchKernel
def boltzmann_forward(K: np.ndarray, S: np.ndarray, e: np.ndarray, un: np.ndarray, beta: float, d: np.ndarray,
                      logp: np.ndarray) -> None:
    """Batched log P: K (N, m, n), S (N, m, m), e (N, n), u~ (N, m) -> d (N, m), logp (N,) in place."""
    N, m, n = K.shape
    for c in prange((N + kernels.CHUNK - 1) // kernels.CHUNK):
        L = np.zeros((m, m))
        for i in range(c * kernels.CHUNK, min(N, (c + 1) * kernels.CHUNK)):
            logp[i] = boltzmann_one(K[i], S[i], e[i], un[i], beta, d[i], L)


@BatchKernel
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
