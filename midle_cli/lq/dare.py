"""Batched, differentiable solution of the discrete-time algebraic Riccati equation (DARE).

    P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q

Each batch goes, by its structure, to one of three compiled forward paths: the closed form of
decoupled scalar equations where A, B, Q and R are all diagonal (``closed_form``), the
structured doubling algorithm (SDA; Chu, Fan and Lin 2005) unrolled for two states and one
input (``pair``), or the same doubling for any other small system (``kernels``). A system
counts as solved only when its closed loop A - BK is certified stable (and, for doubling, the
iterate has settled), because doubling can settle on a wrong fixed point (P = 0 when Q = 0
and A is unstable).

Backward, the same for every path: implicit differentiation (East et al. 2020, Prop. 2) in
adjoint form. At the optimal gain K the envelope theorem gives the Stein equation

    dP = Acl' dP Acl + dQ + K' dR K + (dA - dB K)' P Acl + Acl' P (dA - dB K),

so for an upstream gradient S = dL/dP one adjoint Stein equation Y = Acl Y Acl' + S gives
    dL/dQ = Y,  dL/dR = K Y K',  dL/dA = 2 P Acl Y,  dL/dB = -2 P Acl Y K'.
The gain K and S = R + B'PB come out of the same solve, with their gradients carried onto P.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Literal, NamedTuple, overload

import numpy as np
import torch
from torch import Tensor

from midle_cli.errors import DareError

# Failure reasons, in the order of the status codes 1..4.
REASON_NONFINITE = "non-finite input"
REASON_R_NOT_PD = "R not positive definite"
REASON_NOT_CONVERGED = "iteration did not settle"
REASON_NOT_STABILISING = "not stabilisable (closed loop not stable)"
REASONS = (REASON_NONFINITE, REASON_R_NOT_PD, REASON_NOT_CONVERGED, REASON_NOT_STABILISING)

MAX_STATES = 20
"""Most states (and commands) of a task. The doubling path's Newton step and its backward each solve a Stein equation
as one dense system in the n^2 entries of X: n^2 (n^2 + 1) doubles per thread (``stein_bytes``: 1.3 MB at 20 states)
by Gauss-Jordan in about (n^2)^3 steps: 45 ms a system at 20 states measured on 2 shared cores (14 ms at 16, 0.18 s at 24),
short enough that Ctrl-C, honoured between systems, ends a run within a second even on a machine loaded sevenfold (a
system at 24 took 1.6 s there). Each further state costs more: 60 states 104 MB and about 40 s a system, 300 states 65 GB."""
KERNEL_WORK = 5e7
"""Work (n^6 + 200 n^3 per system, about 1e9 a second) of one compiled call; a batch is cut into such calls, between which Ctrl-C is
honoured (compiled code cannot be interrupted)."""
PATHS = ("diagonal", "pair", "doubling")
Path = Literal["diagonal", "pair", "doubling"]
_POOL = threading.Lock()  # numba's thread pool must not be entered from two threads at once
_launched = False  # numba's thread pool has been started in this process


class DareParts(NamedTuple):
    """Forward results of a flat batch, shared by the solver and its backward."""

    P: Tensor  # (N, n, n)
    K: Tensor  # (N, m, n) the optimal gain (R + B'PB)^{-1} B'PA
    S: Tensor  # (N, m, m) R + B'PB
    Acl: Tensor  # (N, n, n) A - BK
    status: Tensor  # (N,) int64: 0 ok, else 1 + index into REASONS


def structure(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> Path:
    """The forward path for a whole batch (N, ., .): diagonal, pair (2 states, 1 input) or doubling."""
    from midle_cli.lq import closed_form

    N, n, m = B.shape
    if n == m and all(closed_form.is_diagonal(X) for X in (A, B, Q, R)):
        return "diagonal"
    return "pair" if (n, m) == (2, 1) else "doubling"


@contextmanager
def pool(N: int) -> Iterator[None]:
    """Numba's threads for a batch of N systems: as many as torch uses, one for small batches.

    A stage that limits torch's threads limits the kernels too; below PARALLEL_MIN systems the
    work is shorter than waking a second thread (and waiting for it on a busy machine). Each
    system is solved alone, so the thread count never changes a result's bits. Measured on 2
    loaded cores (best of 15, pair path): 20,000 lander models 2.5 M/s on 2 threads against 2.0 M/s
    on 1, 1,000 systems no faster on 2; a serial compiled copy of a kernel saves about 20 us a call
    (64 systems: median 34 us against 55 us), under 0.1 % of a teach stage, so there is one copy.
    """
    import numba  # loaded on first use: a CLI command that solves nothing does not pay for it

    from midle_cli.lq.kernels import PARALLEL_MIN

    # OpenMP's workers spin for a while after each parallel call, taking a core from torch and from
    # every other process on a shared machine; numba's own work queue sleeps instead. Measured in the
    # same run on 2 loaded cores, pair path on 2 threads: 1,000 systems 0.09-0.13 M/s on OpenMP against 2.9 M/s on the
    # work queue, 20,000 systems 1.9-2.6 M/s on either.
    numba.config.THREADING_LAYER = "workqueue"  # type: ignore[attr-defined]
    with _POOL:
        _launch_keeping_torch_threads(numba)
        threads = 1 if N < PARALLEL_MIN else min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
        numba.set_num_threads(max(1, threads))
        yield


def _launch_keeping_torch_threads(numba: Any) -> None:
    """Start numba's thread pool (once per process) without changing torch's intra-op thread count.

    An OpenMP layer (numba's, were it chosen over the work queue) runs on the OpenMP runtime torch
    loaded, and starting it sets that runtime's thread count to NUMBA_NUM_THREADS. Left alone, a first solve inside a stage that
    runs torch on one thread would switch torch to every core for the rest of the stage, so the
    stage's bytes would depend on whether an earlier stage in the same process had solved a DARE.
    """
    global _launched
    if _launched:
        return
    before = torch.get_num_threads()
    numba.get_num_threads()  # the first query starts the pool
    torch.set_num_threads(before)
    _launched = True


def stein_bytes(n: int) -> int:
    """Bytes of one dense Stein system for n states: n^2 unknowns, n^2 (n^2 + 1) doubles."""
    return 8 * n * n * (n * n + 1)


def in_calls(kernel: Any, n: int, *arrays: np.ndarray) -> None:
    """Run a batch kernel over (N, ...) arrays in calls of at most KERNEL_WORK each, so Ctrl-C is honoured between them."""
    N = arrays[0].shape[0]
    rows = max(1, int(KERNEL_WORK // (n**6 + 200 * n**3)))
    for start in range(0, max(N, 1), rows):
        kernel(*(a[start:start + rows] if a.shape[0] == N else a for a in arrays))  # K, S, Acl have no rows for P alone


def as_array(X: Tensor) -> np.ndarray:
    """A float64 CPU array of a tensor's values (a view where it already is one)."""
    return X.detach().to("cpu", torch.float64).contiguous().numpy()


def solve_arrays(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, path: Path | None = None,
                 gains: bool = True) -> tuple[np.ndarray, ...]:
    """solve_parts on float64 arrays: (P, K, S, Acl, status), never raising for bad systems.

    Square batches try the closed form first; it checks each system's structure as it goes (one
    pass over the data), and one non-diagonal system sends the whole batch to the doubling.
    Without ``gains`` K, S and Acl come back with no rows: a solve for P alone writes a quarter
    of the memory, which is most of the cost of the closed form.
    """
    from midle_cli.lq import closed_form, kernels, pair

    N, n, m = b.shape
    rows = N if gains else 0
    P, K, S, Acl = np.empty((N, n, n)), np.empty((rows, m, n)), np.empty((rows, m, m)), np.empty((rows, n, n))
    status = np.empty(N, dtype=np.int64)
    with pool(N):
        if path in (None, "diagonal") and n == m:
            closed_form.diagonal_forward(a, b, q, r, P, K, S, Acl, status)  # type: ignore[call-arg]
            if not (status == closed_form.NOT_DIAGONAL).any():
                return P, K, S, Acl, status
        natural = "pair" if (n, m) == (2, 1) else "doubling"
        if path not in (None, "doubling", natural):
            raise ValueError(f"solve_parts: path {path!r} does not fit these systems (n = {n}, m = {m}, structure {natural!r})")
        if (path or natural) == "pair":
            pair.pair_forward(a, b, q, r, P, K, S, Acl, status)
        else:
            in_calls(kernels.dare_forward, n, a, b, q, r, P, K, S, Acl, status)
    return P, K, S, Acl, status


def solve_parts(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, path: Path | None = None) -> DareParts:
    """Solve a flat batch of DAREs; never raises for bad systems (their status says why).

    Args:
        A: (N, n, n), B: (N, n, m), Q: (N, n, n), R: (N, m, m).
        path: force a forward path (tests); None picks it by structure().
    """
    parts = solve_arrays(as_array(A), as_array(B), as_array(Q), as_array(R), path)
    return DareParts(*(torch.from_numpy(X).to(A.device) for X in parts))


def failure_error(status: Tensor, batch_shape: torch.Size) -> DareError:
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
    """(P, K, S) of flat batches (N, ., .), with the adjoint Stein backward; failed systems give NaN."""

    @staticmethod
    def forward(ctx: Any, A: Tensor, B: Tensor, Q: Tensor, R: Tensor, path: Path | None) -> tuple[Tensor, ...]:  # type: ignore[override]
        parts = solve_parts(A, B, Q, R, path)
        ctx.save_for_backward(A, B, *parts)
        ctx.mark_non_differentiable(parts.status)
        P, K, S = parts.P, parts.K, parts.S
        if parts.status.numpy().any():  # the copies are made only where some system failed (numpy: no thread hand-off)
            bad = (parts.status != 0)[:, None, None]
            P, K, S = (X.masked_fill(bad, float("nan")) for X in (P, K, S))
        return P, K, S, parts.status

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, gP: Tensor, gK: Tensor, gS: Tensor, _g_status: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        from midle_cli.lq import kernels

        A, B, P, K, S, Acl, status = ctx.saved_tensors
        N = B.shape[0]
        gA, gB, gQ, gR = (np.empty(X.shape) for X in (A, B, A, S))
        ins = [as_array(torch.nan_to_num(X)) for X in (A, B, P, K, S, Acl)] + [status.cpu().numpy()]
        ups = [as_array(torch.nan_to_num(X)) for X in (gP, gK, gS)]
        with pool(N):
            in_calls(kernels.dare_backward, B.shape[1], *ins, *ups, gA, gB, gQ, gR)
        return (*(torch.from_numpy(X).to(A.device) for X in (gA, gB, gQ, gR)), None)


def _flat(A: Tensor, B: Tensor, Q: Tensor, R: Tensor) -> tuple[torch.Size, list[Tensor]]:
    """Check shapes, broadcast the batch dimensions and flatten them: (batch, [(N, ., .)] * 4)."""
    n, m = B.shape[-2], B.shape[-1]
    if A.shape[-2:] != (n, n) or Q.shape[-2:] != (n, n) or R.shape[-2:] != (m, m):
        raise ValueError(
            f"solve_dare: expected A (...,{n},{n}), B (...,{n},{m}), Q (...,{n},{n}), R (...,{m},{m}); "
            f"got A {tuple(A.shape)}, B {tuple(B.shape)}, Q {tuple(Q.shape)}, R {tuple(R.shape)}"
        )
    batch = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2], Q.shape[:-2], R.shape[:-2])
    flat = [X.to(torch.float64).expand(*batch, *X.shape[-2:]).reshape(-1, *X.shape[-2:]) for X in (A, B, Q, R)]
    return batch, flat


def solve_gain(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, path: Path | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """P, the gain K = (R + B'PB)^{-1} B'PA and S = R + B'PB in one solve, differentiable in all inputs.

    Args:
        A: (..., n, n), B: (..., n, m), Q: (..., n, n), R: (..., m, m), as for solve_dare.
        path: force a forward path (tests); None picks it by structure.

    Returns:
        P (..., n, n), K (..., m, n), S (..., m, m), float64.

    Raises:
        DareError: as solve_dare.
    """
    batch, flat = _flat(A, B, Q, R)
    P, K, S, status = _DareFunction.apply(*flat, path)
    if status.numpy().any():
        raise failure_error(status, batch)
    n, m = B.shape[-2], B.shape[-1]
    return P.reshape(*batch, n, n), K.reshape(*batch, m, n), S.reshape(*batch, m, m)


@overload
def solve_dare(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, return_mask: Literal[False] = False, path: Path | None = None) -> Tensor: ...
@overload
def solve_dare(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, return_mask: Literal[True], path: Path | None = None) -> tuple[Tensor, Tensor]: ...


def solve_dare(
    A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, return_mask: bool = False, path: Path | None = None
) -> Tensor | tuple[Tensor, Tensor]:
    """Stabilising solution P of the DARE for a batch of systems, differentiable in all inputs.

    Args:
        A: (..., n, n) state matrices.
        B: (..., n, m) input matrices.
        Q: (..., n, n) state costs (symmetrised).
        R: (..., m, m) input costs (symmetrised; must be positive definite).
        return_mask: instead of raising for failed systems, return ``(P, ok)`` with NaN in
            the P of failed systems and ``ok`` a (...,) bool mask.
        path: force a forward path, "diagonal", "pair" or "doubling" (tests); None picks it by structure.

    Returns:
        P: (..., n, n), float64; or ``(P, ok)`` when ``return_mask``.

    Raises:
        DareError: some systems have non-finite entries, a non-positive-definite R, or no
            certified stabilising solution; names how many and the first indices.
    """
    batch, flat = _flat(A, B, Q, R)
    n = B.shape[-2]
    if torch.is_grad_enabled() and any(X.requires_grad for X in (A, B, Q, R)):
        P, _K, _S, status = _DareFunction.apply(*flat, path)
    else:  # nothing to differentiate: P alone, no gains kept for a backward
        a, b, q, r = (as_array(X) for X in flat)
        p, _k, _s, _acl, st = solve_arrays(a, b, q, r, path, gains=False)
        P, status = torch.from_numpy(p).to(A.device), torch.from_numpy(st)
        if st.any():
            P = P.masked_fill(torch.from_numpy(st != 0)[:, None, None].to(A.device), float("nan"))
    P = P.reshape(*batch, n, n)
    if return_mask:
        return P, (status == 0).reshape(batch)
    if status.numpy().any():
        raise failure_error(status, batch)
    return P
