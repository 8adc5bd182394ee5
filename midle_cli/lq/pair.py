"""The doubling solve of ``kernels`` unrolled for two states and one input (the lunar lander).

The same algorithm, checks and status codes as the general kernel, in scalars: G = b b' / r
is rank one, W = I + G H is inverted by pivoted elimination, the iterates
H and G are kept symmetric as three numbers, and the Newton step's Stein equation for a
symmetric 2x2 X is a 3x3 linear system. No arrays are allocated per system.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from midle_cli.lq.kernels import CHUNK, MAX_ITER, MAX_SQUARINGS, NONFINITE, NOT_CONVERGED, NOT_STABILISING, OK, R_NOT_PD, REL_TOL


@njit(cache=True, error_model="numpy")
def sym_stein(f11: float, f12: float, f21: float, f22: float, s11: float, s12: float, s22: float) -> tuple[float, float, float]:
    """Symmetric X = F X F' + S for 2x2 F, as (I - M) (x11, x12, x22) = (s11, s12, s22), by Cramer's rule."""
    m11, m12, m13 = 1.0 - f11 * f11, -2.0 * f11 * f12, -f12 * f12
    m21, m22, m23 = -f11 * f21, 1.0 - (f11 * f22 + f12 * f21), -f12 * f22
    m31, m32, m33 = -f21 * f21, -2.0 * f21 * f22, 1.0 - f22 * f22
    c1, c2, c3 = m22 * m33 - m23 * m32, m23 * m31 - m21 * m33, m21 * m32 - m22 * m31
    det = m11 * c1 + m12 * c2 + m13 * c3
    x11 = (s11 * c1 + m12 * (m23 * s22 - s12 * m33) + m13 * (s12 * m32 - m22 * s22)) / det
    x12 = (m11 * (s12 * m33 - m23 * s22) + s11 * c2 + m13 * (m21 * s22 - s12 * m31)) / det
    x22 = (m11 * (m22 * s22 - s12 * m32) + m12 * (s12 * m31 - m21 * s22) + s11 * c3) / det
    return x11, x12, x22


@njit(cache=True, error_model="numpy")
def inverse(w11: float, w12: float, w21: float, w22: float) -> tuple[float, float, float, float]:
    """W^{-1} of a 2x2 matrix by elimination with partial pivoting (the general kernel's, unrolled)."""
    if abs(w21) > abs(w11):  # pivot on the second row: W^{-1} = (P W)^{-1} P with the rows swapped
        j11, j12, j21, j22 = inverse(w21, w22, w11, w12)
        return j12, j11, j22, j21
    l = w21 / w11
    u22 = w22 - l * w12
    i21, i22 = -l / u22, 1.0 / u22
    return (1.0 - w12 * i21) / w11, -w12 * i22 / w11, i21, i22


@njit(cache=True, error_model="numpy")
def doubling(a11: float, a12: float, a21: float, a22: float, g11: float, g12: float, g22: float, h11: float, h12: float,
             h22: float) -> tuple[float, float, float, bool]:
    """Doubling on symmetric G, H; returns the settled H (P) and whether it settled."""
    for _ in range(MAX_ITER):
        w11, w12 = 1.0 + g11 * h11 + g12 * h12, g11 * h12 + g12 * h22
        w21, w22 = g12 * h11 + g22 * h12, 1.0 + g12 * h12 + g22 * h22
        i11, i12, i21, i22 = inverse(w11, w12, w21, w22)
        wa11, wa12 = i11 * a11 + i12 * a21, i11 * a12 + i12 * a22  # W^{-1} A
        wa21, wa22 = i21 * a11 + i22 * a21, i21 * a12 + i22 * a22
        wg11, wg12 = i11 * g11 + i12 * g12, i11 * g12 + i12 * g22  # W^{-1} G
        wg21, wg22 = i21 * g11 + i22 * g12, i21 * g12 + i22 * g22
        t11, t12 = h11 * wa11 + h12 * wa21, h11 * wa12 + h12 * wa22  # H W^{-1} A
        t21, t22 = h12 * wa11 + h22 * wa21, h12 * wa12 + h22 * wa22
        n11 = h11 + a11 * t11 + a21 * t21
        n12 = h12 + 0.5 * ((a11 * t12 + a21 * t22) + (a12 * t11 + a22 * t21))
        n22 = h22 + a12 * t12 + a22 * t22
        u11, u12 = a11 * wg11 + a12 * wg21, a11 * wg12 + a12 * wg22  # A W^{-1} G
        u21, u22 = a21 * wg11 + a22 * wg21, a21 * wg12 + a22 * wg22
        g11, g12, g22 = g11 + u11 * a11 + u12 * a12, g12 + 0.5 * ((u11 * a21 + u12 * a22) + (u21 * a11 + u22 * a12)), \
            g22 + u21 * a21 + u22 * a22
        a11, a12, a21, a22 = a11 * wa11 + a12 * wa21, a11 * wa12 + a12 * wa22, a21 * wa11 + a22 * wa21, a21 * wa12 + a22 * wa22
        change = (n11 - h11) ** 2 + 2.0 * (n12 - h12) ** 2 + (n22 - h22) ** 2
        size = n11 * n11 + 2.0 * n12 * n12 + n22 * n22
        h11, h12, h22 = n11, n12, n22
        if not math.isfinite(size):
            return h11, h12, h22, False
        if math.sqrt(change) <= REL_TOL * math.sqrt(size):
            return h11, h12, h22, True
    return h11, h12, h22, False


@njit(cache=True, error_model="numpy")
def stable(c11: float, c12: float, c21: float, c22: float) -> bool:
    """The certificate of ``kernels.certified_stable`` for a 2x2 matrix."""
    for _ in range(MAX_SQUARINGS):
        norm = math.sqrt(c11 * c11 + c12 * c12 + c21 * c21 + c22 * c22)
        if norm < 1.0:
            return True
        if not norm < 1e100:
            return False
        c11, c12, c21, c22 = c11 * c11 + c12 * c21, c11 * c12 + c12 * c22, c21 * c11 + c22 * c21, c21 * c12 + c22 * c22
    return False


@njit(cache=True, error_model="numpy")
def pair_one(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
             Acl: np.ndarray) -> int:
    """One (2 states, 1 input) system: P, K, S, Acl in place; returns its status code."""
    a11, a12, a21, a22, b1, b2, r = A[0, 0], A[0, 1], A[1, 0], A[1, 1], B[0, 0], B[1, 0], R[0, 0]
    q11, q12, q22 = Q[0, 0], 0.5 * (Q[0, 1] + Q[1, 0]), Q[1, 1]
    for v in (a11, a12, a21, a22, b1, b2, r, q11, Q[0, 1], Q[1, 0], q22):
        if not math.isfinite(v):
            return NONFINITE
    if not r > 0.0:
        return R_NOT_PD
    p11, p12, p22, settled = doubling(a11, a12, a21, a22, b1 * b1 / r, b1 * b2 / r, b2 * b2 / r, q11, q12, q22)
    for newton in range(2):  # gain, one Newton step, gain again
        c1, c2 = b1 * p11 + b2 * p12, b1 * p12 + b2 * p22  # B'P
        s = r + c1 * b1 + c2 * b2
        k1, k2 = (c1 * a11 + c2 * a21) / s, (c1 * a12 + c2 * a22) / s
        l11, l12, l21, l22 = a11 - b1 * k1, a12 - b1 * k2, a21 - b2 * k1, a22 - b2 * k2  # Acl
        if newton == 1:
            break
        m11, m12 = p11 * l11 + p12 * l21, p11 * l12 + p12 * l22  # P Acl
        m21, m22 = p12 * l11 + p22 * l21, p12 * l12 + p22 * l22
        e11 = q11 + r * k1 * k1 + l11 * m11 + l21 * m21 - p11
        e12 = q12 + r * k1 * k2 + 0.5 * ((l11 * m12 + l21 * m22) + (l12 * m11 + l22 * m21)) - p12
        e22 = q22 + r * k2 * k2 + l12 * m12 + l22 * m22 - p22
        x11, x12, x22 = sym_stein(l11, l21, l12, l22, e11, e12, e22)  # X = Acl' X Acl + residual
        p11, p12, p22 = p11 + x11, p12 + x12, p22 + x22
    P[0, 0], P[0, 1], P[1, 0], P[1, 1] = p11, p12, p12, p22
    K[0, 0], K[0, 1], S[0, 0] = k1, k2, s
    Acl[0, 0], Acl[0, 1], Acl[1, 0], Acl[1, 1] = l11, l12, l21, l22
    if not (math.isfinite(p11) and math.isfinite(p12) and math.isfinite(p22)) or not stable(l11, l12, l21, l22):
        return NOT_STABILISING
    return OK if settled else NOT_CONVERGED


@njit(cache=True, error_model="numpy", parallel=True)
def pair_forward(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
                 Acl: np.ndarray, status: np.ndarray) -> None:
    """Batched 2-state, 1-input solve: (N, 2, 2), (N, 2, 1), (N, 2, 2), (N, 1, 1) -> outputs in place (K, S, Acl unless they have no rows)."""
    N, gains = A.shape[0], K.shape[0] > 0
    for c in prange((N + CHUNK - 1) // CHUNK):
        k, s, acl = np.empty((1, 2)), np.empty((1, 1)), np.empty((2, 2))  # where the caller wants P alone
        for i in range(c * CHUNK, min(N, (c + 1) * CHUNK)):
            if gains:
                status[i] = pair_one(A[i], B[i], Q[i], R[i], P[i], K[i], S[i], Acl[i])
            else:
                status[i] = pair_one(A[i], B[i], Q[i], R[i], P[i], k, s, acl)
