"""Batched, differentiable solution of the discrete-time algebraic Riccati equation (DARE).

    P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q

Forward: the structured doubling algorithm (SDA; Chu, Fan and Lin 2005), which converges
quadratically. A system counts as solved only when the iterate has settled *and* the closed
loop A - BK is certified stable, because doubling can settle on a wrong fixed point (P = 0
when Q = 0 and A is unstable).

Backward: implicit differentiation (East et al. 2020, Prop. 2) in adjoint form. At the
optimal gain K the envelope theorem gives the Stein equation

    dP = Acl' dP Acl + dQ + K' dR K + (dA - dB K)' P Acl + Acl' P (dA - dB K),

so for an upstream gradient S = dL/dP one adjoint Stein equation Y = Acl Y Acl' + S gives
    dL/dQ = Y,  dL/dR = K Y K',  dL/dA = 2 P Acl Y,  dL/dB = -2 P Acl Y K'.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple, overload

import torch
from torch import Tensor

from midle_cli.errors import DareError
from midle_cli.lq import soa

# Failure reasons, in the order they are reported.
REASON_NONFINITE = "non-finite input"
REASON_R_NOT_PD = "R not positive definite"
REASON_NOT_CONVERGED = "iteration did not settle"
REASON_NOT_STABILISING = "not stabilisable (closed loop not stable)"
REASONS = (REASON_NONFINITE, REASON_R_NOT_PD, REASON_NOT_CONVERGED, REASON_NOT_STABILISING)

MAX_ITER = 64
REL_TOL = 1e-6
MAX_SQUARINGS = 40


class DareSolution(NamedTuple):
    """Forward results in batch-last layout, shared by the solver and its backward."""

    P: Tensor  # (n, n, N)
    K: Tensor  # (m, n, N)
    Acl: Tensor  # (n, n, N)
    status: Tensor  # (N,) int: 0 ok, else 1 + index into REASONS


def _sda(A: Tensor, G: Tensor, H: Tensor, active: Tensor) -> tuple[Tensor, Tensor]:
    """Doubling iteration on (n, n, N) tensors; returns (P, settled mask).

    Systems leave the working batch as soon as they settle: most need 5-7 doublings, a few
    near-marginal ones 12 or more, and the stragglers should not cost the whole batch.
    """
    n = A.shape[0]
    P = H.clone()
    settled = torch.zeros_like(active)
    idx = torch.nonzero(active).flatten()
    A, G, H = A[..., idx], G[..., idx], H[..., idx]
    pending = torch.ones(idx.numel(), dtype=torch.bool, device=A.device)
    for _ in range(MAX_ITER):
        if idx.numel() == 0:
            break
        W = soa.eye(n, idx.numel(), A) + soa.mm(G, H)
        V = soa.solve(W, torch.cat([A, G], dim=1))  # W^{-1} [A | G]
        WA, WG = V[:, :n], V[:, n:]
        H_next = H + soa.mm(soa.mm(soa.tr(A), H), WA)  # H + A' H W^{-1} A
        G = G + soa.mm(soa.mm(A, WG), soa.tr(A))  # G + A W^{-1} G A'
        A = soa.mm(A, WA)  # A W^{-1} A
        change = soa.frob(H_next - H)
        H = H_next
        size = soa.frob(H)
        finite = torch.isfinite(size)  # also false when the norm overflows: a diverging iterate
        done = pending & ((change <= REL_TOL * size) | ~finite)
        if bool(done.any()):
            P[..., idx[done]] = H[..., done]
            settled[idx[done]] = finite[done]
            pending = pending & ~done
        remaining = int(pending.sum())
        if remaining == 0:
            break
        if remaining <= idx.numel() // 2:  # shrink the working batch to the unsettled systems
            A, G, H, idx, pending = A[..., pending], G[..., pending], H[..., pending], idx[pending], pending[pending]
    P[..., idx[pending]] = H[..., pending]
    return soa.sym(P), settled


def stein(F: Tensor, S: Tensor) -> Tensor:
    """Solve X = F X F' + S for X, as (I - F (x) F) vec(X) = vec(S); (n, n, N) tensors."""
    n, N = F.shape[0], F.shape[-1]
    kron = (F[:, None, :, None, :] * F[None, :, None, :, :]).reshape(n * n, n * n, N)
    return soa.solve(soa.eye(n * n, N, F) - kron, S.reshape(n * n, 1, N)).reshape(n, n, N)


def _gain(A: Tensor, B: Tensor, R: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
    """K = (R + B'PB)^{-1} B'PA and the closed loop Acl = A - BK."""
    BtP = soa.mm(soa.tr(B), P)
    K = soa.solve(R + soa.mm(BtP, B), soa.mm(BtP, A))
    return K, A - soa.mm(B, K)


def _certified_stable(Acl: Tensor) -> Tensor:
    """Sound test of spectral radius < 1: some power Acl^(2^k) has Frobenius norm < 1.

    A power whose norm passes 1e100 counts as diverging (unstable, or so far from normal
    that it is not a usable closed loop).
    """
    certified = torch.zeros(Acl.shape[-1], dtype=torch.bool, device=Acl.device)
    idx = torch.arange(Acl.shape[-1], device=Acl.device)
    M = Acl
    for _ in range(MAX_SQUARINGS):
        norm = soa.frob(M)
        certified[idx[norm < 1.0]] = True
        undecided = (norm >= 1.0) & (norm < 1e100)  # NaN norms fall out here too
        if not bool(undecided.any()):
            break
        M, idx = M[..., undecided], idx[undecided]  # only undecided systems are squared again
        M = soa.mm(M, M)
    return certified


def solve_soa(A: Tensor, B: Tensor, Q: Tensor, R: Tensor) -> DareSolution:
    """Solve a batch of DAREs given in batch-last layout; never raises for bad systems.

    Args:
        A: (n, n, N), B: (n, m, N), Q: (n, n, N), R: (m, m, N), float64.
    """
    n, m, N = B.shape
    finite = torch.stack([torch.isfinite(X).all(0).all(0) for X in (A, B, Q, R)]).all(0)
    Rs = soa.sym(torch.where(finite, R, soa.eye(m, N, R)))
    r_pd = soa.is_positive_definite(Rs) | ~finite
    active = finite & r_pd
    # Inactive systems get a harmless stand-in so that they cannot poison the batch.
    A_ = torch.where(active, A, torch.zeros_like(A))
    B_ = torch.where(active, B, torch.zeros_like(B))
    Q_ = torch.where(active, soa.sym(Q), soa.eye(n, N, Q))
    R_ = torch.where(active, Rs, soa.eye(m, N, R))
    G = soa.mm(B_, soa.solve(R_, soa.tr(B_)))  # B R^{-1} B'
    P, settled = _sda(A_, G, Q_, active)
    K, Acl = _gain(A_, B_, R_, P)
    # One Newton (Hewer) step removes the rounding doubling accumulates on ill-conditioned P.
    residual = Q_ + soa.mm(soa.mm(soa.tr(K), R_), K) + soa.mm(soa.mm(soa.tr(Acl), P), Acl) - P
    P = soa.sym(P + stein(soa.tr(Acl), soa.sym(residual)))
    K, Acl = _gain(A_, B_, R_, P)
    stable = _certified_stable(Acl)
    status = torch.zeros(N, dtype=torch.int64, device=A.device)
    diverged = ~torch.isfinite(P).all(0).all(0)
    checks = ((1, ~finite), (2, ~r_pd), (4, diverged | ~stable), (3, ~settled))
    for code, bad in checks:  # the first failing check names the reason
        status = torch.where((status == 0) & bad, torch.full_like(status, code), status)
    return DareSolution(P, K, Acl, status)


def _failure_error(status: Tensor, batch_shape: torch.Size) -> DareError:
    """One error naming how many systems failed, why, and the first few indices."""
    failed = torch.nonzero(status > 0).flatten()
    reasons: dict[str, int] = {}
    for code, name in enumerate(REASONS, start=1):
        count = int((status == code).sum())
        if count:
            reasons[name] = count
    first = [tuple(int(i) for i in torch.unravel_index(k, batch_shape)) if batch_shape else () for k in failed[:5]]
    shown = ", ".join(f"{idx if len(idx) != 1 else idx[0]} ({REASONS[int(status[k]) - 1]})" for idx, k in zip(first, failed[:5]))
    why = "; ".join(f"{v} {k}" for k, v in reasons.items())
    return DareError(
        f"Riccati equation has no certified stabilising solution for {len(failed)} of "
        f"{int(status.numel())} systems ({why}); first: {shown}. Fix: keep B away from zero "
        "and R positive definite (check theta bounds and task constants).",
        failed_indices=first,
        reasons=reasons,
    )


class _DareFunction(torch.autograd.Function):
    """P = DARE(A, B, Q, R) on flat batches (N, ., .), with the adjoint Stein backward."""

    @staticmethod
    def forward(ctx: Any, A: Tensor, B: Tensor, Q: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        sol = solve_soa(soa.to_soa(A), soa.to_soa(B), soa.to_soa(Q), soa.to_soa(R))
        ok = sol.status == 0
        P = torch.where(ok, sol.P, torch.full_like(sol.P, float("nan")))
        ctx.save_for_backward(sol.P, sol.K, sol.Acl, ok)
        ctx.mark_non_differentiable(sol.status)
        return soa.from_soa(P), sol.status

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_P: Tensor, _grad_status: Tensor) -> tuple[Tensor, ...]:  # type: ignore[override]
        P, K, Acl, ok = ctx.saved_tensors
        S = soa.sym(soa.to_soa(torch.nan_to_num(grad_P)))
        Y = stein(Acl, S)  # adjoint Stein equation Y = Acl Y Acl' + S
        PAY = soa.mm(soa.mm(P, Acl), Y)
        grad_A = 2.0 * PAY
        grad_B = -2.0 * soa.mm(PAY, soa.tr(K))
        grad_Q = Y
        grad_R = soa.mm(soa.mm(K, Y), soa.tr(K))
        grads = (grad_A, grad_B, grad_Q, grad_R)
        return tuple(soa.from_soa(torch.where(ok, g, torch.zeros_like(g))) for g in grads)


@overload
def solve_dare(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, return_mask: Literal[False] = False) -> Tensor: ...
@overload
def solve_dare(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, return_mask: Literal[True]) -> tuple[Tensor, Tensor]: ...


def solve_dare(
    A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, return_mask: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """Stabilising solution P of the DARE for a batch of systems, differentiable in all inputs.

    Args:
        A: (..., n, n) state matrices.
        B: (..., n, m) input matrices.
        Q: (..., n, n) state costs (symmetrised).
        R: (..., m, m) input costs (symmetrised; must be positive definite).
        return_mask: instead of raising for failed systems, return ``(P, ok)`` with NaN in
            the P of failed systems and ``ok`` a (...,) bool mask.

    Returns:
        P: (..., n, n), float64; or ``(P, ok)`` when ``return_mask``.

    Raises:
        DareError: some systems have non-finite entries, a non-positive-definite R, or no
            certified stabilising solution; names how many and the first indices.
    """
    n, m = B.shape[-2], B.shape[-1]
    if A.shape[-2:] != (n, n) or Q.shape[-2:] != (n, n) or R.shape[-2:] != (m, m):
        raise ValueError(
            f"solve_dare: expected A (...,{n},{n}), B (...,{n},{m}), Q (...,{n},{n}), R (...,{m},{m}); "
            f"got A {tuple(A.shape)}, B {tuple(B.shape)}, Q {tuple(Q.shape)}, R {tuple(R.shape)}"
        )
    batch = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2], Q.shape[:-2], R.shape[:-2])
    flat = [
        X.to(torch.float64).expand(*batch, *X.shape[-2:]).reshape(-1, *X.shape[-2:])
        for X in (A, B, Q, R)
    ]
    P, status = _DareFunction.apply(*flat)
    P = P.reshape(*batch, n, n)
    ok = (status == 0).reshape(batch)
    if return_mask:
        return P, ok
    if not bool(ok.all()):
        raise _failure_error(status, batch)
    return P
