"""The doubling solve of ``kernels`` unrolled for two states and one input (the lunar lander).

The same algorithm, checks and status codes as the general kernel, in scalars: G = b b' / r
is rank one, W = I + G H is inverted by pivoted elimination, the iterates
H and G are kept symmetric as three numbers, and the Newton step's Stein equation for a
symmetric 2x2 X is a 3x3 linear system. Systems go LANES at a time through the iteration and the
Newton step, each lane with its own scalars in the rows of one small scratch array, so that the
compiler vectorises across systems; a lane's operations are those of a system solved alone, so
its bits never depend on the systems beside it. No arrays are allocated per system.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from midle_cli.lq.kernels import CHUNK, MAX_ITER, MAX_SQUARINGS, NONFINITE, NOT_CONVERGED, NOT_STABILISING, OK, R_NOT_PD, REL_TOL, BatchKernel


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


# Systems iterated together. The compiler vectorises the loop over them 4 wide, 4 vectors at a time, so it
# needs 16: doubling 20,000 lander models took 0.08 us per system at 16 lanes, 1.1 us at 8, 0.7 us one at a time.
LANES = 16
# Rows of a block's scratch (rows, LANES): the iterates A_k, G_k, H_k, then each lane's flags and results.
_A11, _A12, _A21, _A22, _G11, _G12, _G22, _H11, _H12, _H22, _TODO, _SETTLED = range(12)
_P11, _P12, _P22, _K1, _K2, _S, _L11, _L12, _L21, _L22 = range(12, 22)
_IA11, _IA12, _IA21, _IA22, _IB1, _IB2, _IR, _IQ11, _IQ12, _IQ22 = range(22, 32)  # each lane's system as given
ROWS = 32


@njit(cache=True, error_model="numpy")
def doubling(w: np.ndarray) -> None:
    """Doubling on symmetric G, H for LANES systems at once, in the rows of w (ROWS, LANES); H ends as P.

    Every lane runs the scalar iteration with the same operations in the same order, so its
    bits do not depend on its neighbours; a lane whose _TODO row is 0 is left as it is (its work is
    done and discarded). The lanes are independent, so the compiler vectorises the loop over
    them and each division's latency is shared by LANES systems instead of paid by one.
    """
    lanes = w.shape[1]  # a trip count the compiler cannot unroll: it vectorises the loop instead
    for _ in range(MAX_ITER):
        left = 0
        for l in range(lanes):
            a11, a12, a21, a22 = w[_A11, l], w[_A12, l], w[_A21, l], w[_A22, l]
            g11, g12, g22, h11, h12, h22 = w[_G11, l], w[_G12, l], w[_G22, l], w[_H11, l], w[_H12, l], w[_H22, l]
            w11, w12 = 1.0 + g11 * h11 + g12 * h12, g11 * h12 + g12 * h22  # W = I + G H
            w21, w22 = g12 * h11 + g22 * h12, 1.0 + g12 * h12 + g22 * h22
            swap = abs(w21) > abs(w11)  # partial pivoting: eliminate below the larger of the first column
            p11, p12, p21, p22 = (w21, w22, w11, w12) if swap else (w11, w12, w21, w22)
            m = p21 / p11
            u22 = p22 - m * p12
            j21, j22 = -m / u22, 1.0 / u22
            j11, j12 = (1.0 - p12 * j21) / p11, -p12 * j22 / p11
            i11, i12, i21, i22 = (j12, j11, j22, j21) if swap else (j11, j12, j21, j22)  # W^{-1}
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
            f11 = g11 + u11 * a11 + u12 * a12
            f12 = g12 + 0.5 * ((u11 * a21 + u12 * a22) + (u21 * a11 + u22 * a12))
            f22 = g22 + u21 * a21 + u22 * a22
            b11, b12 = a11 * wa11 + a12 * wa21, a11 * wa12 + a12 * wa22
            b21, b22 = a21 * wa11 + a22 * wa21, a21 * wa12 + a22 * wa22
            change = (n11 - h11) ** 2 + 2.0 * (n12 - h12) ** 2 + (n22 - h22) ** 2
            size = n11 * n11 + 2.0 * n12 * n12 + n22 * n22
            go = w[_TODO, l] != 0.0
            done = math.sqrt(change) <= REL_TOL * math.sqrt(size)
            finite = abs(size) < math.inf
            w[_A11, l], w[_A12, l] = (b11 if go else a11), (b12 if go else a12)
            w[_A21, l], w[_A22, l] = (b21 if go else a21), (b22 if go else a22)
            w[_G11, l], w[_G12, l], w[_G22, l] = (f11 if go else g11), (f12 if go else g12), (f22 if go else g22)
            w[_H11, l], w[_H12, l], w[_H22, l] = (n11 if go else h11), (n12 if go else h12), (n22 if go else h22)
            w[_SETTLED, l] = (1.0 if finite and done else 0.0) if go else w[_SETTLED, l]
            more = go and finite and not done
            w[_TODO, l] = 1.0 if more else 0.0
            left += 1 if more else 0
        if left == 0:
            return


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
def finish(w: np.ndarray) -> None:
    """Every lane after doubling: gain, one Newton step and gain again, into w's result rows (vectorised like ``doubling``)."""
    for l in range(w.shape[1]):
        a11, a12, a21, a22, b1, b2, r = w[_IA11, l], w[_IA12, l], w[_IA21, l], w[_IA22, l], w[_IB1, l], w[_IB2, l], w[_IR, l]
        q11, q12, q22 = w[_IQ11, l], w[_IQ12, l], w[_IQ22, l]
        p11, p12, p22 = w[_H11, l], w[_H12, l], w[_H22, l]
        c1, c2 = b1 * p11 + b2 * p12, b1 * p12 + b2 * p22  # B'P
        s = r + c1 * b1 + c2 * b2
        k1, k2 = (c1 * a11 + c2 * a21) / s, (c1 * a12 + c2 * a22) / s
        l11, l12, l21, l22 = a11 - b1 * k1, a12 - b1 * k2, a21 - b2 * k1, a22 - b2 * k2  # Acl
        m11, m12 = p11 * l11 + p12 * l21, p11 * l12 + p12 * l22  # P Acl
        m21, m22 = p12 * l11 + p22 * l21, p12 * l12 + p22 * l22
        e11 = q11 + r * k1 * k1 + l11 * m11 + l21 * m21 - p11  # the Riccati residual
        e12 = q12 + r * k1 * k2 + 0.5 * ((l11 * m12 + l21 * m22) + (l12 * m11 + l22 * m21)) - p12
        e22 = q22 + r * k2 * k2 + l12 * m12 + l22 * m22 - p22
        x11, x12, x22 = sym_stein(l11, l21, l12, l22, e11, e12, e22)  # Newton: X = Acl' X Acl + residual
        p11, p12, p22 = p11 + x11, p12 + x12, p22 + x22
        c1, c2 = b1 * p11 + b2 * p12, b1 * p12 + b2 * p22
        s = r + c1 * b1 + c2 * b2
        k1, k2 = (c1 * a11 + c2 * a21) / s, (c1 * a12 + c2 * a22) / s
        w[_P11, l], w[_P12, l], w[_P22, l], w[_K1, l], w[_K2, l], w[_S, l] = p11, p12, p22, k1, k2, s
        w[_L11, l], w[_L12, l], w[_L21, l], w[_L22, l] = a11 - b1 * k1, a12 - b1 * k2, a21 - b2 * k1, a22 - b2 * k2


@njit(cache=True, error_model="numpy")
def solve_block(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, lo: int, hi: int, w: np.ndarray,
                status: np.ndarray) -> None:
    """Systems lo .. hi - 1 (at most LANES) of a batch: status[lo:hi], and for those that reach the end P, K, S, Acl in w's rows."""
    for l in range(LANES):
        i = lo + l
        w[_TODO, l], w[_SETTLED, l] = 0.0, 0.0
        for row in range(_A11, _H22 + 1):  # lanes past the batch or with bad inputs iterate on zeros, discarded
            w[row, l] = 0.0
        for row in range(_IA11, _IQ22 + 1):
            w[row, l] = 0.0
        if i >= hi:
            continue
        a11, a12, a21, a22, b1, b2, r = A[i, 0, 0], A[i, 0, 1], A[i, 1, 0], A[i, 1, 1], B[i, 0, 0], B[i, 1, 0], R[i, 0, 0]
        q11, q12, q22 = Q[i, 0, 0], 0.5 * (Q[i, 0, 1] + Q[i, 1, 0]), Q[i, 1, 1]
        status[i] = OK
        for v in (a11, a12, a21, a22, b1, b2, r, q11, Q[i, 0, 1], Q[i, 1, 0], q22):
            if not math.isfinite(v):
                status[i] = NONFINITE
        if status[i] == OK and not r > 0.0:
            status[i] = R_NOT_PD
        if status[i] != OK:
            continue
        w[_A11, l], w[_A12, l], w[_A21, l], w[_A22, l] = a11, a12, a21, a22
        w[_G11, l], w[_G12, l], w[_G22, l] = b1 * b1 / r, b1 * b2 / r, b2 * b2 / r
        w[_H11, l], w[_H12, l], w[_H22, l], w[_TODO, l] = q11, q12, q22, 1.0
        w[_IA11, l], w[_IA12, l], w[_IA21, l], w[_IA22, l], w[_IB1, l], w[_IB2, l], w[_IR, l] = a11, a12, a21, a22, b1, b2, r
        w[_IQ11, l], w[_IQ12, l], w[_IQ22, l] = q11, q12, q22
    doubling(w)
    finish(w)
    for i in range(lo, hi):
        l = i - lo
        if status[i] != OK:
            continue
        if not (math.isfinite(w[_P11, l]) and math.isfinite(w[_P12, l]) and math.isfinite(w[_P22, l])) or \
                not stable(w[_L11, l], w[_L12, l], w[_L21, l], w[_L22, l]):
            status[i] = NOT_STABILISING
        elif w[_SETTLED, l] == 0.0:
            status[i] = NOT_CONVERGED


@njit(cache=True, error_model="numpy")
def lane_result(w: np.ndarray, l: int, P: np.ndarray, Acl: np.ndarray) -> tuple[float, float, float]:
    """Lane l's P and Acl into (2, 2) arrays; returns its gain (k1, k2) and S."""
    P[0, 0], P[0, 1], P[1, 0], P[1, 1] = w[_P11, l], w[_P12, l], w[_P12, l], w[_P22, l]
    Acl[0, 0], Acl[0, 1], Acl[1, 0], Acl[1, 1] = w[_L11, l], w[_L12, l], w[_L21, l], w[_L22, l]
    return w[_K1, l], w[_K2, l], w[_S, l]


@BatchKernel
def pair_forward(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, K: np.ndarray, S: np.ndarray,
                 Acl: np.ndarray, status: np.ndarray) -> None:
    """Batched 2-state, 1-input solve: (N, 2, 2), (N, 2, 1), (N, 2, 2), (N, 1, 1) -> outputs in place (K, S, Acl unless they have no rows)."""
    N, gains = A.shape[0], K.shape[0] > 0
    for c in prange((N + CHUNK - 1) // CHUNK):
        w, acl = np.empty((ROWS, LANES)), np.empty((2, 2))  # acl: where the caller wants P alone
        end = min(N, (c + 1) * CHUNK)
        for lo in range(c * CHUNK, end, LANES):
            solve_block(A, B, Q, R, lo, min(end, lo + LANES), w, status)
            for i in range(lo, min(end, lo + LANES)):
                if status[i] in (NONFINITE, R_NOT_PD):  # nothing was solved
                    continue
                k1, k2, s = lane_result(w, i - lo, P[i], Acl[i] if gains else acl)
                if gains:
                    K[i, 0, 0], K[i, 0, 1], S[i, 0, 0] = k1, k2, s
