"""The Boltzmann log-likelihood and its gradient in one compiled pass per system, for two structures.

For diagonal systems (the arm, goal and preference tasks) and for two states with one input
(the lander), one kernel solves the DARE, evaluates log P(u | x) and, where asked, its gradient
in A, B, Q, R, e = x - x_g and d (that of u~ = u - c), with no array per system. The gradient is
the general adjoint of ``kernels.backward_one`` (see ``likelihood``) written out for each
structure: with diagonal P, K, S and Acl = A - BK every product is elementwise and the adjoint
Stein equation Y = Acl Y Acl' + C has Y_ij = C_ij / (1 - c_i c_j); with one input S is a scalar
and the Stein equation a 3x3 linear system. The backward of the autograd
function then only scales these per-system gradients by the upstream gradient.

Gradient arrays with no rows ask for log P alone. A system that fails has status > 0 (its
log P and gradient are not written); a non-diagonal system stops the diagonal kernel's batch
(status NOT_DIAGONAL), which then goes the general way.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from midle_cli.lq import closed_form, kernels, pair
from midle_cli.lq.kernels import CHUNK, OK, BatchKernel

LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True, error_model="numpy")
def diagonal_gradient(a: np.ndarray, b: np.ndarray, p: np.ndarray, k: np.ndarray, s: np.ndarray, c: np.ndarray, e: np.ndarray,
                      d: np.ndarray, beta: float, Z: np.ndarray, T: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray,
                      gR: np.ndarray, ge: np.ndarray, gd: np.ndarray) -> None:
    """d log P of one diagonal system into (n, n) gA, gB, gQ, gR and (n,) ge, gd.

    Args:
        a, b, p, k, s, c: (n,) the diagonals of A, B, P, K, S and Acl.
        e, d: (n,) x - x_g and u~ + K e.
        Z, T: (n, n) scratch.
    """
    n = a.shape[0]
    for i in range(n):
        gd[i] = -2.0 * beta * s[i] * d[i]
        ge[i] = k[i] * gd[i]
    for i in range(n):
        for j in range(n):
            Z[i, j] = gd[i] * e[j] / s[i]  # Z = S^-T dlogP/dK
            T[i, j] = (0.5 / s[i] if i == j else 0.0) - beta * d[i] * d[j] - Z[i, j] * k[j]  # dlogP/dS - Z K'
    for i in range(n):
        for j in range(i, n):  # Y = Acl Y Acl' + sym(B Z A' + B T B'), elementwise for diagonal Acl
            cij = b[i] * Z[i, j] * a[j] + b[i] * T[i, j] * b[j]
            cji = b[j] * Z[j, i] * a[i] + b[j] * T[j, i] * b[i]
            gQ[i, j] = gQ[j, i] = 0.5 * (cij + cji) / (1.0 - c[i] * c[j])
    for i in range(n):
        for j in range(n):
            y = gQ[i, j]
            gA[i, j] = p[i] * b[i] * Z[i, j] + 2.0 * p[i] * c[i] * y
            gB[i, j] = p[i] * a[i] * Z[j, i] + p[i] * b[i] * (T[i, j] + T[j, i]) - 2.0 * p[i] * c[i] * y * k[j]
            gR[i, j] = 0.5 * (T[i, j] + T[j, i]) + k[i] * y * k[j]


@BatchKernel
def diagonal_loglik(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, e: np.ndarray, un: np.ndarray, beta: float,
                    logp: np.ndarray, status: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray, gR: np.ndarray,
                    ge: np.ndarray, gd: np.ndarray) -> None:
    """Batched diagonal solve + log P (+ gradient unless gA has no rows): (N, n, n) A, B, Q, R, (N, n) e, u~ -> outputs in place."""
    N, n, _ = a.shape
    nn, grads = n * n, gA.shape[0] > 0
    af, bf, qf, rf = a.reshape(N, nn), b.reshape(N, nn), q.reshape(N, nn), r.reshape(N, nn)
    for ch in prange((N + CHUNK - 1) // CHUNK):
        P, K, S, C = np.empty((1, nn)), np.empty((1, nn)), np.empty((1, nn)), np.empty((1, nn))
        dv, av, bv, pv, kv, sv, cv = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        Z, T = np.empty((n, n)), np.empty((n, n))
        for i in range(ch * CHUNK, min(N, (ch + 1) * CHUNK)):
            st = closed_form.diagonal_one(af, bf, qf, rf, i, n, P, K, S, C, 0)
            status[i] = st
            if st != OK:
                continue
            logdet, quad = 0.0, 0.0
            for j in range(n):
                jj = j * (n + 1)
                av[j], bv[j], pv[j], kv[j], sv[j], cv[j] = af[i, jj], bf[i, jj], P[0, jj], K[0, jj], S[0, jj], C[0, jj]
                dv[j] = un[i, j] + kv[j] * e[i, j]
                logdet += math.log(sv[j])
                quad += sv[j] * dv[j] * dv[j]
            logp[i] = 0.5 * (n * math.log(2.0 * beta) + logdet) - 0.5 * n * LOG_2PI - beta * quad
            if grads:
                diagonal_gradient(av, bv, pv, kv, sv, cv, e[i], dv, beta, Z, T, gA[i], gB[i], gQ[i], gR[i], ge[i], gd[i])


@njit(cache=True, error_model="numpy")
def sym_stein_pivoted(F: np.ndarray, s11: float, s12: float, s22: float, W: np.ndarray) -> tuple[float, float, float]:
    """Symmetric X = F X F' + S for 2x2 F, as the 3x3 system of ``pair.sym_stein`` solved with pivoting in W (3, 4).

    Cramer's rule loses digits when the closed loop is slow (I - F (x) F nearly singular);
    the adjoint is then as accurate as the general kernel's.
    """
    f11, f12, f21, f22 = F[0, 0], F[0, 1], F[1, 0], F[1, 1]
    W[0, 0], W[0, 1], W[0, 2], W[0, 3] = 1.0 - f11 * f11, -2.0 * f11 * f12, -f12 * f12, s11
    W[1, 0], W[1, 1], W[1, 2], W[1, 3] = -f11 * f21, 1.0 - (f11 * f22 + f12 * f21), -f12 * f22, s12
    W[2, 0], W[2, 1], W[2, 2], W[2, 3] = -f21 * f21, -2.0 * f21 * f22, 1.0 - f22 * f22, s22
    kernels.gauss_jordan(W, 3)
    return W[0, 3], W[1, 3], W[2, 3]


@njit(cache=True, error_model="numpy")
def pair_gradient(A: np.ndarray, B: np.ndarray, P: np.ndarray, k1: float, k2: float, s: float, Acl: np.ndarray, e: np.ndarray,
                  d: float, beta: float, W: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray, gR: np.ndarray,
                  ge: np.ndarray, gd: np.ndarray) -> None:
    """d log P of one (2 states, 1 input) system, in scalars: gain K = (k1, k2), S = s, W (3, 4) scratch; into gA ... gd."""
    b1, b2, p11, p12, p22 = B[0, 0], B[1, 0], P[0, 0], 0.5 * (P[0, 1] + P[1, 0]), P[1, 1]
    g = -2.0 * beta * s * d
    gd[0], ge[0], ge[1] = g, k1 * g, k2 * g
    z1, z2 = g * e[0] / s, g * e[1] / s  # Z = S^-1 dlogP/dK
    t = 0.5 / s - beta * d * d - (z1 * k1 + z2 * k2)  # T = dlogP/dS - Z K'
    pb1, pb2 = p11 * b1 + p12 * b2, p12 * b1 + p22 * b2  # P B
    za1, za2 = z1 * A[0, 0] + z2 * A[0, 1], z1 * A[1, 0] + z2 * A[1, 1]  # (Z A')_j
    c11, c22 = b1 * za1 + t * b1 * b1, b2 * za2 + t * b2 * b2
    c12 = 0.5 * ((b1 * za2 + t * b1 * b2) + (b2 * za1 + t * b2 * b1))
    y11, y12, y22 = sym_stein_pivoted(Acl, c11, c12, c22, W)  # Y = Acl Y Acl' + C
    m11, m12 = p11 * Acl[0, 0] + p12 * Acl[1, 0], p11 * Acl[0, 1] + p12 * Acl[1, 1]  # P Acl
    m21, m22 = p12 * Acl[0, 0] + p22 * Acl[1, 0], p12 * Acl[0, 1] + p22 * Acl[1, 1]
    w11, w12, w21, w22 = m11 * y11 + m12 * y12, m11 * y12 + m12 * y22, m21 * y11 + m22 * y12, m21 * y12 + m22 * y22  # P Acl Y
    gA[0, 0], gA[0, 1] = pb1 * z1 + 2.0 * w11, pb1 * z2 + 2.0 * w12
    gA[1, 0], gA[1, 1] = pb2 * z1 + 2.0 * w21, pb2 * z2 + 2.0 * w22
    pa1 = (p11 * A[0, 0] + p12 * A[1, 0]) * z1 + (p11 * A[0, 1] + p12 * A[1, 1]) * z2  # (P A Z')_i
    pa2 = (p12 * A[0, 0] + p22 * A[1, 0]) * z1 + (p12 * A[0, 1] + p22 * A[1, 1]) * z2
    gB[0, 0] = pa1 + 2.0 * pb1 * t - 2.0 * (w11 * k1 + w12 * k2)
    gB[1, 0] = pa2 + 2.0 * pb2 * t - 2.0 * (w21 * k1 + w22 * k2)
    gQ[0, 0], gQ[0, 1], gQ[1, 0], gQ[1, 1] = y11, y12, y12, y22
    gR[0, 0] = t + k1 * k1 * y11 + 2.0 * k1 * k2 * y12 + k2 * k2 * y22


@BatchKernel
def pair_loglik(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, e: np.ndarray, un: np.ndarray, beta: float,
                logp: np.ndarray, status: np.ndarray, gA: np.ndarray, gB: np.ndarray, gQ: np.ndarray, gR: np.ndarray,
                ge: np.ndarray, gd: np.ndarray) -> None:
    """Batched 2-state, 1-input solve + log P (+ gradient unless gA has no rows), in place."""
    N, grads = A.shape[0], gA.shape[0] > 0
    for ch in prange((N + CHUNK - 1) // CHUNK):
        w, P, Acl, W = np.empty((pair.ROWS, pair.LANES)), np.empty((2, 2)), np.empty((2, 2)), np.empty((3, 4))
        end = min(N, (ch + 1) * CHUNK)
        for lo in range(ch * CHUNK, end, pair.LANES):
            pair.solve_block(A, B, Q, R, lo, min(end, lo + pair.LANES), w, status)
            for i in range(lo, min(end, lo + pair.LANES)):
                if status[i] != OK:
                    continue
                k1, k2, s = pair.lane_result(w, i - lo, P, Acl)
                d = un[i, 0] + k1 * e[i, 0] + k2 * e[i, 1]
                logp[i] = 0.5 * (math.log(2.0 * beta) + math.log(s)) - 0.5 * LOG_2PI - beta * s * d * d
                if grads:
                    pair_gradient(A[i], B[i], P, k1, k2, s, Acl, e[i], d, beta, W, gA[i], gB[i], gQ[i], gR[i], ge[i], gd[i])
