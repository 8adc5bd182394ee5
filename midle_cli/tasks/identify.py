"""System identification of a linear task from logged steps: A, B (and the arm's motor bias w) by least squares.

Model per output row r: x'_r = A_r x + B_r u + C_r s + noise, with C = B diag(w) and s the bias's
sign regressor, in one of two forms:

- ``goal``: s = -sign(x - x_g), the linear task's own x' = A x + B (u - sign(x - x_g) * w);
- ``command``: s = sign(u), a motor that loses a constant amount against the direction it is
  driven (x' = A x + B (u + sign(u) * w)), as the MuJoCo arm's weak motor does. The two agree
  while a person commands toward the goal (sign(u) = -sign(x - x_g)); they part where a robot's
  correction turns the executed command away from it, which demo robots do on purpose.

``auto`` fits both and keeps the one with the smaller residual sum of squares (same number of
coefficients, so this is also the AIC choice). Ordinary least squares per row gives the
coefficients, their standard errors sigma_r^2 (X'X)^-1, and the residual; w = diag(B^-1 C)
with standard errors by the delta method. u is the executed command (what moved the robot).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from midle_cli.errors import InvalidInputError

BIAS_FORMS = ("auto", "goal", "command")
"""How the motor bias's sign is read: the better of the two by residual, from the goal error, or from the command."""


class Identified(NamedTuple):
    """Least-squares estimates of a linear task's dynamics, with standard errors and the fit's residual."""

    A: np.ndarray  # (n, n)
    B: np.ndarray  # (n, m)
    w: np.ndarray | None  # (m,) motor bias, when fitted
    se_A: np.ndarray  # (n, n) standard errors
    se_B: np.ndarray  # (n, m)
    se_w: np.ndarray | None  # (m,)
    residual_rms: np.ndarray  # (n,) root-mean-square residual per state entry
    r2: np.ndarray  # (n,) share of the variance of x' - x explained
    frames: int  # steps used
    bias_form: str | None = None  # 'goal' or 'command' when w was fitted
    rss: dict[str, float] = {}  # residual sum of squares of each bias form fitted


def identify(
    x: np.ndarray, u: np.ndarray, x_next: np.ndarray, goal: np.ndarray | None = None, source: str = "demos", bias: str = "goal",
) -> Identified:
    """Fit x' = A x + B u (+ B diag(w) s, s the ``bias`` form's sign regressor, when ``goal`` is given) to (N, n), (N, m), (N, n) steps."""
    if goal is None:
        return _fit(x, u, x_next, None, source)
    if bias not in BIAS_FORMS:
        raise ValueError(f"bias form must be one of {BIAS_FORMS}, got {bias!r}")
    n, m = x.shape[1], u.shape[1]
    if n != m:
        raise InvalidInputError(f"{source}: a motor bias needs as many commands as states (n = {n}, m = {m}); fix: --no-bias")
    signs = {"goal": -np.sign(x - goal), "command": np.sign(u)}
    forms = ("goal", "command") if bias == "auto" else (bias,)
    fits = {form: _fit(x, u, x_next, signs[form], source, form) for form in forms}
    rss = {form: float(f.residual_rms @ f.residual_rms * f.frames) for form, f in fits.items()}
    best = min(forms, key=lambda form: rss[form])
    return fits[best]._replace(rss=rss)


def _fit(x: np.ndarray, u: np.ndarray, x_next: np.ndarray, sign: np.ndarray | None, source: str, form: str | None = None) -> Identified:
    """One least-squares fit of x' on [x, u] (and the bias's sign regressor ``sign`` (N, m))."""
    N, n = x.shape
    m = u.shape[1]
    X = np.concatenate([x, u] + ([] if sign is None else [sign]), axis=1)  # (N, p)
    p = X.shape[1]
    if N <= p:
        raise InvalidInputError(f"{source}: {N} steps for {p} coefficients per state entry; fix: identify from more demos")
    rank = np.linalg.matrix_rank(X)
    if rank < p:
        raise InvalidInputError(f"{source}: the logged states and commands do not excite every coefficient (rank {rank} of {p}): "
                                "a command or state entry is constant or a copy of another; fix: demos that move every axis")
    beta, *_ = np.linalg.lstsq(X, x_next, rcond=None)  # (p, n)
    resid = x_next - X @ beta
    sigma2 = (resid**2).sum(0) / (N - p)  # (n,)
    inv = np.linalg.inv(X.T @ X)  # (p, p)
    se = np.sqrt(np.outer(np.diag(inv), sigma2))  # (p, n)
    A, B = beta[:n].T, beta[n : n + m].T
    w = se_w = None
    if sign is not None:
        C = beta[n + m :].T
        w = np.diag(np.linalg.solve(B, C)).copy()
        se_w = _delta_se(beta, inv, sigma2, n, m)
    change = x_next - x
    total = ((change - change.mean(0)) ** 2).sum(0)
    r2 = 1.0 - (resid**2).sum(0) / np.where(total > 0, total, np.nan)
    return Identified(A, B, w, se[:n].T, se[n : n + m].T, se_w, np.sqrt((resid**2).mean(0)), r2, N, form, {})


def _delta_se(beta: np.ndarray, inv: np.ndarray, sigma2: np.ndarray, n: int, m: int) -> np.ndarray:
    """Standard errors of w = diag(B^-1 C) by the delta method (rows of beta independent, each with cov sigma_r^2 inv)."""
    def w_of(b: np.ndarray) -> np.ndarray:
        return np.diag(np.linalg.solve(b[n : n + m].T, b[n + m :].T))

    base = w_of(beta)
    var = np.zeros(m)
    h = 1e-7
    for r in range(beta.shape[1]):  # output row r: its coefficients beta[:, r]
        grad = np.zeros((beta.shape[0], m))
        for k in range(beta.shape[0]):
            bumped = beta.copy()
            bumped[k, r] += h
            grad[k] = (w_of(bumped) - base) / h
        var += sigma2[r] * np.einsum("km,kl,lm->m", grad, inv, grad)
    return np.sqrt(var)


TARGET_PULL = 0.02
"""Per step, 1 - A_ii beyond this is a state pulled back towards something: velocity commands leave A = I (the arm, the lander)."""
TARGET_MATCH = 0.3
"""|(1 - A_ii) - B_ii| within this share of 1 - A_ii: x'_i = (1 - k) x_i + k u_i, a blend of the state and its command."""
COUPLING = 0.5
"""An off-diagonal |B_ij| over this share of the smaller of |B_ii|, |B_jj|: the command's axes are turned against the state's."""


def target_entries(found: Identified) -> list[int]:
    """State entries whose identified step x'_i = A_ii x_i + B_ii u_i is a blend (1 - A_ii about B_ii > 0): u_i is a position target.

    A position controller closing a fraction k of the gap to its target a each step gives x' = x + k (a - x) = (1 - k) x + k a,
    so least squares on (x, a) finds A_ii = 1 - k and B_ii = k; a velocity command leaves A_ii = 1. Needs as many commands as
    states, entry i commanding state i.
    """
    n, m = found.B.shape
    if n != m:
        return []
    out = []
    for i in range(n):
        pull, gain = 1.0 - float(found.A[i, i]), float(found.B[i, i])
        if pull > TARGET_PULL and gain > 0 and abs(pull - gain) <= TARGET_MATCH * pull:
            out.append(i)
    return out


def coupled_entries(B: np.ndarray) -> list[tuple[int, int, float]]:
    """Off-diagonal entries (i, j, |B_ij| / min(|B_ii|, |B_jj|)) over COUPLING, largest first (square part of B only)."""
    k = min(B.shape)
    out = []
    for i in range(k):
        for j in range(k):
            if i == j:
                continue
            floor = min(abs(float(B[i, i])), abs(float(B[j, j])))
            ratio = abs(float(B[i, j])) / floor if floor > 0 else float("inf")
            if ratio > COUPLING:
                out.append((i, j, ratio))
    return sorted(out, key=lambda e: -e[2])


def as_targets(x: np.ndarray, u: np.ndarray, x_next: np.ndarray, source: str = "demos") -> Identified:
    """The same steps read as position targets: x' = A x + B (u - x), so that A = I when the robot closes a share of the gap."""
    return _fit(x, u - x, x_next, None, source)


def goal_gap(x: np.ndarray, goal: np.ndarray, lengths: list[int]) -> tuple[float, float]:
    """Medians over episodes (frames contiguous, ``lengths`` each) of the goal's distance to the nearest state, and of how far the
    state moves in one (the norm of its range): a goal the states never come near was not where the operator aimed."""
    bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    near, extent = [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            near.append(float(np.linalg.norm(x[a:b] - goal[a:b], axis=1).min()))
            extent.append(float(np.linalg.norm(x[a:b].max(0) - x[a:b].min(0))))
    return (float(np.median(near)), float(np.median(extent))) if near else (0.0, 0.0)
