"""The batched DARE on each forward path against scipy, its adjoint gradient against finite differences, its failures."""

from __future__ import annotations

import functools
import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from midle_cli.errors import DareError
from midle_cli.lq import solve_dare
from midle_cli.lq.dare import solve_gain, solve_parts, structure

f64 = torch.float64


def random_systems(N: int, n: int, m: int, seed: int, radius: tuple[float, float] = (0.3, 1.4)):
    """Random stabilisable systems: A scaled to a spectral radius in `radius`, Q and R positive definite."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(N, n, n, generator=g, dtype=f64)
    rho = torch.linalg.eigvals(A).abs().amax(-1)
    target = radius[0] + (radius[1] - radius[0]) * torch.rand(N, generator=g, dtype=f64)
    A = A * (target / rho)[:, None, None]
    B = torch.randn(N, n, m, generator=g, dtype=f64)
    M = torch.randn(N, n, n, generator=g, dtype=f64)
    Q = M @ M.transpose(1, 2) + 0.1 * torch.eye(n, dtype=f64)
    M = torch.randn(N, m, m, generator=g, dtype=f64)
    R = M @ M.transpose(1, 2) + 0.1 * torch.eye(m, dtype=f64)
    return A, B, Q, R


def diagonal_systems(N: int, n: int, seed: int):
    """Random diagonal systems with |a| up to 1.5 (unstable open loop) and b away from zero."""
    g = torch.Generator().manual_seed(seed)
    a = 3.0 * torch.rand(N, n, generator=g, dtype=f64) - 1.5
    b = (0.05 + torch.rand(N, n, generator=g, dtype=f64)) * torch.sign(torch.randn(N, n, generator=g, dtype=f64))
    q = 0.05 + torch.rand(N, n, generator=g, dtype=f64)
    r = 0.05 + 5.0 * torch.rand(N, n, generator=g, dtype=f64)
    return tuple(torch.diag_embed(x) for x in (a, b, q, r))


def lander_systems(N: int, seed: int):
    """The lunar lander's internal models: A = [[1, 0.2], [0, 1]], B = [0, b], b in [0.05, 1.5], Q = I, R = 5."""
    g = torch.Generator().manual_seed(seed)
    b = 0.05 + 1.45 * torch.rand(N, generator=g, dtype=f64)
    A = torch.tensor([[1.0, 0.2], [0.0, 1.0]], dtype=f64).expand(N, 2, 2)
    B = torch.stack([torch.zeros_like(b), b], -1)[:, :, None]
    return A, B, torch.eye(2, dtype=f64).expand(N, 2, 2), torch.full((N, 1, 1), 5.0, dtype=f64)


def scipy_solutions(A, B, Q, R) -> np.ndarray:
    """scipy's stabilising P of each system: (N, n, n)."""
    return np.stack([sl.solve_discrete_are(A[i].numpy(), B[i].numpy(), Q[i].numpy(), R[i].numpy()) for i in range(A.shape[0])])


def scipy_rel_errors(A, B, Q, R, P, conditioning: bool = False, refs: np.ndarray | None = None):
    """Max-entry error of each P relative to scipy's (``refs``, or solved here); with ``conditioning`` also max|P| / max|Q| of scipy's P."""
    refs = scipy_solutions(A, B, Q, R) if refs is None else refs
    scale = np.abs(refs).max(axis=(1, 2))
    errs = np.abs(P.numpy() - refs).max(axis=(1, 2)) / scale
    cond = scale / np.abs(Q.numpy()).max(axis=(1, 2))
    return (errs, cond) if conditioning else errs


SYSTEMS = {  # systems: at least 1,000 each
    "diagonal 3x3": lambda: diagonal_systems(1000, 3, seed=1),
    "random 2x1": lambda: random_systems(1000, 2, 1, seed=2),
    "lander": lambda: lander_systems(1000, seed=3),
    "random 3x2": lambda: random_systems(1000, 3, 2, seed=4),
}


@functools.cache
def reference(systems: str) -> tuple[tuple[torch.Tensor, ...], np.ndarray]:
    """The named systems and scipy's P of each, solved once for every path that is checked on them."""
    A, B, Q, R = SYSTEMS[systems]()
    return (A, B, Q, R), scipy_solutions(A, B, Q, R)


CASES = {  # case -> (the path it is forced through, the path dispatch picks, the systems)
    "diagonal": ("diagonal", "diagonal", "diagonal 3x3"),
    "pair": ("pair", "pair", "random 2x1"),
    "pair-lander": ("pair", "pair", "lander"),
    "doubling": ("doubling", "doubling", "random 3x2"),
    "doubling-2x1": ("doubling", "pair", "random 2x1"),
    "doubling-lander": ("doubling", "pair", "lander"),
}


@pytest.mark.parametrize("case", CASES)
def test_matches_scipy_on_each_path(case: str) -> None:
    path, natural, systems = CASES[case]
    (A, B, Q, R), refs = reference(systems)
    assert structure(*(x.contiguous().numpy() for x in (A, B, Q, R))) == natural
    P = solve_dare(A, B, Q, R, path=path)  # type: ignore[arg-type]
    errs, cond = scipy_rel_errors(A, B, Q, R, P, conditioning=True, refs=refs)
    # A nearly uncontrollable pair has a huge P that no solver (scipy included) fixes to 1e-9; judge those loosely.
    sound = cond < 1e4
    assert sound.mean() > 0.97
    assert errs[sound].max() <= 1e-9
    assert errs.max() <= 1e-6


@pytest.mark.parametrize("n,m,N", [(3, 3, 300), (3, 1, 200), (4, 2, 200)])
def test_doubling_matches_scipy_on_other_sizes(n: int, m: int, N: int) -> None:
    A, B, Q, R = random_systems(N, n, m, seed=n * 10 + m)
    assert scipy_rel_errors(A, B, Q, R, solve_dare(A, B, Q, R)).max() <= 1e-9


@pytest.mark.parametrize("n,m", [(3, 1), (2, 1)])
def test_matches_scipy_on_near_marginal_systems(n: int, m: int) -> None:
    # Open-loop eigenvalues within 1e-3 of the unit circle, on both sides (2 x 1: the pair path).
    A, B, Q, R = random_systems(200, n, m, seed=7, radius=(0.999, 1.001))
    assert scipy_rel_errors(A, B, Q, R, solve_dare(A, B, Q, R)).max() <= 1e-9


def test_every_path_gives_the_same_systems_the_same_answer() -> None:
    # Diagonal systems through the closed form and the doubling; 2 x 1 systems through the pair path and the doubling;
    # a few failures of each kind mixed in, which every path must report alike.
    for paths, (A, B, Q, R) in ((("diagonal", "doubling"), diagonal_systems(300, 3, seed=5)),
                                (("pair", "doubling"), random_systems(300, 2, 1, seed=6))):
        A, B, Q, R = A.clone(), B.clone(), Q.clone(), R.clone()
        A[10, 0, 0] = float("nan")
        R[11] = -R[11]
        A[12], B[12] = 2.0 * torch.eye(A.shape[-1], dtype=f64), 0.0
        parts = [solve_parts(A, B, Q, R, path) for path in paths]
        assert torch.equal(parts[0].status, parts[1].status)
        assert parts[0].status[10:13].tolist() == [1, 2, 4] and int((parts[0].status != 0).sum()) == 3
        ok = parts[0].status == 0
        for X, Y in zip(parts[0][:4], parts[1][:4]):
            rel = (X[ok] - Y[ok]).abs().amax((1, 2)) / X[ok].abs().amax((1, 2))
            assert rel.max() < 1e-11


def test_a_system_gets_the_same_bits_alone_as_among_any_neighbours() -> None:
    # The pair path iterates systems side by side; each must come out as if solved alone, whichever systems share its
    # block (fast, slow, failing) and wherever the batch ends, so that results never depend on how a batch is cut.
    A, B, Q, R = (x.clone() for x in random_systems(203, 2, 1, seed=8))
    A[:40:3], B[:40:3] = lander_systems(14, seed=9)[0], lander_systems(14, seed=9)[1]
    A[5, 1, 1], R[17], B[18] = float("inf"), 0.0, 0.0
    whole = solve_parts(A, B, Q, R, "pair")
    for i in range(A.shape[0]):
        alone = solve_parts(A[i:i + 1], B[i:i + 1], Q[i:i + 1], R[i:i + 1], "pair")
        assert int(alone.status[0]) == int(whole.status[i])
        if int(alone.status[0]) in (0, 3, 4):  # solved (or tried): every output has the same bits (NaN where it failed)
            assert all(torch.allclose(X[0], Y[i], rtol=0, atol=0, equal_nan=True) for X, Y in zip(alone[:4], whole[:4])), i
    assert whole.status[[5, 17, 18]].tolist() == [1, 2, 4]
    rest = solve_parts(A[100:], B[100:], Q[100:], R[100:], "pair")
    assert all(torch.equal(X, Y[100:]) for X, Y in zip(rest[:4], whole[:4]))


@pytest.mark.parametrize("path", ["diagonal", "pair", "doubling"])
def test_the_threaded_and_the_serial_copy_of_each_kernel_agree_bit_for_bit(path: str) -> None:
    # A batch of PARALLEL_MIN systems or more runs a kernel's threaded copy, a smaller one its serial copy (same source).
    from midle_cli.lq.kernels import PARALLEL_MIN

    N = PARALLEL_MIN + 37
    systems = {"diagonal": lambda: diagonal_systems(N, 3, seed=11), "pair": lambda: random_systems(N, 2, 1, seed=12),
               "doubling": lambda: random_systems(N, 3, 2, seed=13)}[path]()
    whole = solve_parts(*systems, path)
    cut = N // 2
    pieces = [solve_parts(*(X[part] for X in systems), path) for part in (slice(None, cut), slice(cut, None))]
    for X, Y, Z in zip(whole[:5], pieces[0][:5], pieces[1][:5]):
        assert torch.equal(X, torch.cat([Y, Z]))
    A, B, Q, R = (X.clone().requires_grad_(True) for X in systems)
    P, K, S = solve_gain(A, B, Q, R)
    (P.sum() + K.sum() + S.sum()).backward()
    parts = []
    for part in (slice(None, cut), slice(cut, None)):
        a, b, q, r = (X[part].detach().clone().requires_grad_(True) for X in systems)
        p, k, s = solve_gain(a, b, q, r)
        (p.sum() + k.sum() + s.sum()).backward()
        parts.append((a.grad, b.grad, q.grad, r.grad))
    for G, g0, g1 in zip((A.grad, B.grad, Q.grad, R.grad), *parts):
        assert torch.equal(G, torch.cat([g0, g1]))


def test_solution_satisfies_the_riccati_equation_and_is_stabilising() -> None:
    A, B, Q, R = random_systems(500, 3, 2, seed=3)
    P = solve_dare(A, B, Q, R)
    S = R + B.transpose(1, 2) @ P @ B
    K = torch.linalg.solve(S, B.transpose(1, 2) @ P @ A)
    residual = A.transpose(1, 2) @ P @ A - A.transpose(1, 2) @ P @ B @ K + Q - P
    assert (residual.abs().amax((1, 2)) / P.abs().amax((1, 2))).max() < 1e-11
    assert torch.linalg.eigvals(A - B @ K).abs().amax(-1).max() < 1.0
    assert torch.allclose(P, P.transpose(1, 2))


def test_gain_and_curvature_come_out_of_the_same_solve() -> None:
    A, B, Q, R = random_systems(50, 3, 2, seed=12)
    P, K, S = solve_gain(A, B, Q, R)
    S_ref = R + B.transpose(1, 2) @ P @ B
    assert torch.allclose(S, S_ref, rtol=1e-12, atol=0)
    assert torch.allclose(K, torch.linalg.solve(S_ref, B.transpose(1, 2) @ P @ A), rtol=1e-10, atol=1e-13)


def test_broadcasts_leading_dimensions() -> None:
    A, B, Q, R = random_systems(6, 2, 1, seed=1)
    P = solve_dare(A.reshape(2, 3, 2, 2), B.reshape(2, 3, 2, 1), Q[0], R[0])
    assert P.shape == (2, 3, 2, 2)
    ref = solve_dare(A, B, Q[:1].expand(6, -1, -1), R[:1].expand(6, -1, -1))
    assert torch.allclose(P.reshape(6, 2, 2), ref, rtol=1e-12, atol=0)


GRAD_CASES = {  # forced path or None (dispatch by structure), systems
    "pair": (None, lambda: random_systems(2, 2, 1, seed=11)),
    "doubling": ("doubling", lambda: random_systems(2, 3, 2, seed=11)),
    "doubling-2x1": ("doubling", lambda: random_systems(2, 2, 1, seed=11)),
    # perturbing an off-diagonal entry leaves the diagonal path, so its finite differences come from the doubling
    "diagonal": (None, lambda: diagonal_systems(2, 2, seed=11)),
}


@pytest.mark.parametrize("case", GRAD_CASES)
def test_gradcheck_of_P_K_S_in_all_inputs(case: str) -> None:
    path, systems = GRAD_CASES[case]
    A, B, Q, R = (x.clone().requires_grad_(True) for x in systems())
    assert torch.autograd.gradcheck(lambda a, b, q, r: solve_gain(a, b, q, r, path=path), (A, B, Q, R), eps=1e-6, atol=1e-5)


def test_gradient_of_a_scalar_loss_matches_finite_differences() -> None:
    A, B, Q, R = random_systems(1, 3, 1, seed=5)
    W = torch.randn(3, 3, dtype=f64, generator=torch.Generator().manual_seed(0))
    loss = lambda a: (solve_dare(a, B, Q, R) * W).sum()  # noqa: E731
    A_ = A.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(A_), A_)
    h = 1e-6
    for i, j in [(0, 0), (1, 2), (2, 1)]:
        E = torch.zeros_like(A)
        E[0, i, j] = h
        fd = (loss(A + E) - loss(A - E)) / (2 * h)
        assert abs(float(grad[0, i, j]) - float(fd)) <= 1e-6 * max(1.0, abs(float(fd)))


@pytest.mark.parametrize("path", ["pair", "doubling"])
def test_unstabilisable_systems_raise_with_count_and_indices(path: str) -> None:
    A, B, Q, R = random_systems(10, 2, 1, seed=2)
    A[3] = torch.tensor([[1.5, 0.0], [0.0, 0.5]], dtype=f64)
    B[3] = torch.tensor([[0.0], [1.0]], dtype=f64)  # the unstable mode is not reachable
    A[7] = 2.0 * torch.eye(2, dtype=f64)
    B[7] = 0.0
    with pytest.raises(DareError, match=r"for 2 of 10 systems .*first: 3 \(not stabilisable.*7 \(") as exc:
        solve_dare(A, B, Q, R, path=path)  # type: ignore[arg-type]
    assert exc.value.failed_indices == [(3,), (7,)]


def test_unreachable_unstable_diagonal_mode_raises_on_the_closed_form() -> None:
    A, B, Q, R = diagonal_systems(5, 3, seed=8)
    A[2, 1, 1], B[2, 1, 1] = 1.2, 0.0
    with pytest.raises(DareError, match=r"for 1 of 5 systems \(1 not stabilisable \(closed loop not stable\)\); first: 2 "):
        solve_dare(A, B, Q, R)


@pytest.mark.parametrize("n,m", [(2, 2), (2, 1)])
def test_indefinite_R_and_nan_inputs_raise(n: int, m: int) -> None:
    A, B, Q, R = random_systems(5, n, m, seed=4) if m == 1 else diagonal_systems(5, n, seed=4)
    R[1] = -torch.eye(m, dtype=f64) if m == 1 else torch.diag(torch.tensor([1.0, -1.0], dtype=f64))
    A[4, 0, 0] = float("nan")
    with pytest.raises(DareError, match=r"for 2 of 5 systems \(1 non-finite input; 1 R not positive definite\)"):
        solve_dare(A, B, Q, R)


def test_indefinite_R_raises_on_the_doubling() -> None:
    A, B, Q, R = random_systems(5, 3, 2, seed=4)
    R[1] = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=f64)
    with pytest.raises(DareError, match=r"for 1 of 5 systems \(1 R not positive definite\); first: 1 "):
        solve_dare(A, B, Q, R)


@pytest.mark.parametrize("path", ["pair", "doubling"])
def test_zero_state_cost_with_unstable_A_is_not_accepted_as_P_zero(path: str) -> None:
    # Doubling settles on P = 0 here; only the closed-loop check reveals that it is wrong.
    A = torch.tensor([[[1.2, 0.0], [0.0, 0.5]]], dtype=f64)
    B = torch.tensor([[[1.0], [1.0]]], dtype=f64)
    with pytest.raises(DareError, match="not stabilisable"):
        solve_dare(A, B, torch.zeros(1, 2, 2, dtype=f64), torch.eye(1, dtype=f64)[None], path=path)  # type: ignore[arg-type]


def test_closed_form_finds_the_stabilising_P_of_zero_state_cost() -> None:
    # q = 0, |a| > 1: the stabilising solution is p = r (a^2 - 1) / b^2, closed loop 1 / a.
    a, b, r = (torch.tensor(v, dtype=f64) for v in ([1.2, -2.0], [1.0, 0.5], [1.0, 3.0]))
    A, B, R = (torch.diag(x)[None] for x in (a, b, r))
    P, K, S = solve_gain(A, B, torch.zeros(1, 2, 2, dtype=f64), R)
    assert torch.allclose(P[0].diagonal(), r * (a**2 - 1) / b**2, rtol=1e-14, atol=0)
    assert torch.allclose((A - B @ K)[0].diagonal(), 1 / a, rtol=1e-14, atol=0)


def test_mask_mode_returns_nan_for_failed_systems_only() -> None:
    A, B, Q, R = random_systems(4, 2, 1, seed=9)
    B[2] = 0.0
    A[2] = 3.0 * torch.eye(2, dtype=f64)
    P, ok = solve_dare(A, B, Q, R, return_mask=True)
    assert ok.tolist() == [True, True, False, True]
    assert torch.isnan(P[2]).all() and torch.isfinite(P[[0, 1, 3]]).all()
    good = solve_dare(A[[0, 1, 3]], B[[0, 1, 3]], Q[[0, 1, 3]], R[[0, 1, 3]])
    assert torch.equal(P[[0, 1, 3]], good)


def test_failed_systems_get_zero_gradient_in_mask_mode() -> None:
    A, B, Q, R = (x.clone() for x in random_systems(3, 3, 2, seed=10))
    A[1], B[1] = 2.0 * torch.eye(3, dtype=f64), 0.0
    A.requires_grad_(True)
    P, ok = solve_dare(A, B, Q, R, return_mask=True)
    P[ok].sum().backward()
    assert A.grad is not None and torch.equal(A.grad[1], torch.zeros(3, 3, dtype=f64)) and A.grad[[0, 2]].abs().sum() > 0


def test_a_path_that_does_not_fit_the_systems_is_refused() -> None:
    A, B, Q, R = random_systems(3, 3, 2, seed=1)
    with pytest.raises(ValueError, match="path 'diagonal' does not fit these systems"):
        solve_dare(A, B, Q, R, path="diagonal")


def test_the_first_solve_of_a_process_leaves_torch_on_the_threads_it_was_given() -> None:
    # numba's OpenMP pool starts on the first solve and shares torch's OpenMP runtime; a fresh process sees that start
    code = ("import torch\n"
            "from midle_cli.lq import solve_dare\n"
            "torch.set_num_threads(1)\n"
            "torch.ones(4).sum()\n"
            "solve_dare(*(torch.eye(2, dtype=torch.float64)[None] for _ in range(4)))\n"
            "print(torch.get_num_threads())\n")
    env = {**os.environ, "NUMBA_NUM_THREADS": "2"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["1"]


def test_batches_go_to_the_kernels_in_calls_between_which_ctrl_c_is_honoured() -> None:
    from midle_cli.lq import dare

    calls: list[int] = []

    def kernel(a: np.ndarray, out: np.ndarray, none: np.ndarray) -> None:
        calls.append(a.shape[0])
        out[:] = a * 2.0
        assert none.shape[0] == 0  # an output the caller does not want (K, S, Acl for P alone) goes whole
        if len(calls) == 2:
            raise KeyboardInterrupt  # what Python raises once the compiled call returns after a Ctrl-C

    n = 20  # 20^6 + 200 * 20^3 = 65.6M units of work a system: one system a call
    a, out = np.arange(5.0)[:, None], np.zeros((5, 1))
    with pytest.raises(KeyboardInterrupt):
        dare.in_calls(kernel, n, a, out, np.empty((0, 1)))
    assert calls == [1, 1] and out[:2, 0].tolist() == [0.0, 2.0] and out[2:, 0].tolist() == [0.0, 0.0, 0.0]
    calls.clear()
    small = np.arange(20_000.0)[:, None]
    dare.in_calls(lambda a, out, none: calls.append(a.shape[0]), 3, small, np.zeros((20_000, 1)), np.empty((0, 1)))
    assert calls == [8157, 8157, 3686]  # 5e7 // (3^6 + 200 * 3^3) systems a call for 3 states


def test_the_state_limit_keeps_one_stein_system_small() -> None:
    from midle_cli.lq.dare import MAX_STATES, stein_bytes

    assert stein_bytes(2) == 8 * 4 * 5 and stein_bytes(MAX_STATES) < 3e6 and stein_bytes(300) > 6e10
    A = torch.eye(MAX_STATES, dtype=torch.float64) * 0.99 + torch.diag(torch.full((MAX_STATES - 1,), 0.01, dtype=torch.float64), 1)
    B, Q, R = 0.4 * torch.eye(MAX_STATES, dtype=torch.float64), torch.eye(MAX_STATES, dtype=torch.float64), torch.eye(MAX_STATES)
    P = solve_dare(A, B, Q, R.double())  # the largest task allowed: the doubling path, with its Stein solves, in one system
    assert structure(A[None].numpy(), B[None].numpy(), Q[None].numpy(), R[None].double().numpy()) == "doubling"
    assert np.allclose(P.numpy(), sl.solve_discrete_are(A.numpy(), B.numpy(), Q.numpy(), R.double().numpy()), atol=1e-8)
