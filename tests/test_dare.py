"""The batched DARE against scipy, its adjoint gradient against finite differences, its failures."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from midle_cli.errors import DareError
from midle_cli.lq import soa, solve_dare
from midle_cli.lq.dare import solve_soa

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


def scipy_rel_errors(A, B, Q, R, P) -> np.ndarray:
    errs = []
    for i in range(A.shape[0]):
        ref = sl.solve_discrete_are(A[i].numpy(), B[i].numpy(), Q[i].numpy(), R[i].numpy())
        errs.append(np.abs(P[i].numpy() - ref).max() / np.abs(ref).max())
    return np.array(errs)


@pytest.mark.parametrize("n,m,N", [(2, 1, 400), (3, 3, 300), (3, 1, 200), (4, 2, 200)])
def test_matches_scipy_on_random_systems(n: int, m: int, N: int) -> None:
    A, B, Q, R = random_systems(N, n, m, seed=n * 10 + m)
    P = solve_dare(A, B, Q, R)
    assert scipy_rel_errors(A, B, Q, R, P).max() <= 1e-9


def test_matches_scipy_on_near_marginal_systems() -> None:
    # Open-loop eigenvalues within 1e-3 of the unit circle, on both sides.
    A, B, Q, R = random_systems(200, 3, 1, seed=7, radius=(0.999, 1.001))
    P = solve_dare(A, B, Q, R)
    assert scipy_rel_errors(A, B, Q, R, P).max() <= 1e-9


def test_solution_satisfies_the_riccati_equation_and_is_stabilising() -> None:
    A, B, Q, R = random_systems(500, 3, 2, seed=3)
    P = solve_dare(A, B, Q, R)
    S = R + B.transpose(1, 2) @ P @ B
    K = torch.linalg.solve(S, B.transpose(1, 2) @ P @ A)
    residual = A.transpose(1, 2) @ P @ A - A.transpose(1, 2) @ P @ B @ K + Q - P
    assert (residual.abs().amax((1, 2)) / P.abs().amax((1, 2))).max() < 1e-11
    assert torch.linalg.eigvals(A - B @ K).abs().amax(-1).max() < 1.0
    assert torch.allclose(P, P.transpose(1, 2))


def test_broadcasts_leading_dimensions() -> None:
    A, B, Q, R = random_systems(6, 2, 1, seed=1)
    P = solve_dare(A.reshape(2, 3, 2, 2), B.reshape(2, 3, 2, 1), Q[0], R[0])
    assert P.shape == (2, 3, 2, 2)
    ref = solve_dare(A, B, Q[:1].expand(6, -1, -1), R[:1].expand(6, -1, -1))
    assert torch.allclose(P.reshape(6, 2, 2), ref, rtol=1e-12, atol=0)


@pytest.mark.parametrize("n,m", [(2, 1), (3, 2)])
def test_gradcheck_all_inputs(n: int, m: int) -> None:
    A, B, Q, R = (x[:2].clone().requires_grad_(True) for x in random_systems(2, n, m, seed=11))
    assert torch.autograd.gradcheck(lambda a, b, q, r: solve_dare(a, b, q, r), (A, B, Q, R), eps=1e-6, atol=1e-5)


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


def test_unstabilisable_systems_raise_with_count_and_indices() -> None:
    A, B, Q, R = random_systems(10, 2, 1, seed=2)
    A[3] = torch.tensor([[1.5, 0.0], [0.0, 0.5]], dtype=f64)
    B[3] = torch.tensor([[0.0], [1.0]], dtype=f64)  # the unstable mode is not reachable
    A[7] = 2.0 * torch.eye(2, dtype=f64)
    B[7] = 0.0
    with pytest.raises(DareError, match=r"for 2 of 10 systems .*first: 3 \(not stabilisable.*7 \(") as exc:
        solve_dare(A, B, Q, R)
    assert exc.value.failed_indices == [(3,), (7,)]


def test_indefinite_R_and_nan_inputs_raise() -> None:
    A, B, Q, R = random_systems(5, 2, 2, seed=4)
    R[1] = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=f64)
    A[4, 0, 0] = float("nan")
    with pytest.raises(DareError, match=r"for 2 of 5 systems \(1 non-finite input; 1 R not positive definite\)"):
        solve_dare(A, B, Q, R)


def test_zero_state_cost_with_unstable_A_is_not_accepted_as_P_zero() -> None:
    # Doubling settles on P = 0 here; only the closed-loop check reveals that it is wrong.
    A = torch.tensor([[[1.2, 0.0], [0.0, 0.5]]], dtype=f64)
    B = torch.tensor([[[1.0], [1.0]]], dtype=f64)
    with pytest.raises(DareError, match="not stabilisable"):
        solve_dare(A, B, torch.zeros(1, 2, 2, dtype=f64), torch.eye(1, dtype=f64)[None])


def test_mask_mode_returns_nan_for_failed_systems_only() -> None:
    A, B, Q, R = random_systems(4, 2, 1, seed=9)
    B[2] = 0.0
    A[2] = 3.0 * torch.eye(2, dtype=f64)
    P, ok = solve_dare(A, B, Q, R, return_mask=True)
    assert ok.tolist() == [True, True, False, True]
    assert torch.isnan(P[2]).all() and torch.isfinite(P[[0, 1, 3]]).all()
    good = solve_dare(A[[0, 1, 3]], B[[0, 1, 3]], Q[[0, 1, 3]], R[[0, 1, 3]])
    assert torch.equal(P[[0, 1, 3]], good)


def test_status_codes_of_the_batch_last_solver() -> None:
    A, B, Q, R = random_systems(3, 2, 1, seed=8)
    B[1] = 0.0
    A[1] = 2.0 * torch.eye(2, dtype=f64)
    sol = solve_soa(*(soa.to_soa(x) for x in (A, B, Q, R)))
    assert sol.status.tolist() == [0, 4, 0]


def test_soa_solve_matches_torch_linalg_solve() -> None:
    g = torch.Generator().manual_seed(0)
    W = torch.randn(500, 4, 4, generator=g, dtype=f64)
    Y = torch.randn(500, 4, 3, generator=g, dtype=f64)
    Z = soa.from_soa(soa.solve(soa.to_soa(W), soa.to_soa(Y)))
    assert torch.allclose(Z, torch.linalg.solve(W, Y), rtol=1e-9, atol=1e-10)


def test_soa_positive_definite_test_matches_eigenvalues() -> None:
    g = torch.Generator().manual_seed(1)
    M = torch.randn(300, 3, 3, generator=g, dtype=f64)
    S = M + M.transpose(1, 2)
    expected = torch.linalg.eigvalsh(S).amin(-1) > 0
    assert torch.equal(soa.is_positive_definite(soa.to_soa(S)), expected)
