"""The fused Boltzmann log-likelihood against the step-by-step policy functions, its gradients against finite differences."""

from __future__ import annotations

import pytest
import torch

from midle_cli import lq
from midle_cli.errors import DareError
from midle_cli.lq import LQModel

f64 = torch.float64


def models(kind: str, batch: int, seed: int) -> LQModel:
    """Random models of one forward path: 'pair' (2 states, 1 input), 'diagonal' (3 x 3 diagonal), 'doubling' (3 states, 2 inputs)."""
    g = torch.Generator().manual_seed(seed)
    n, m = {"pair": (2, 1), "diagonal": (3, 3), "doubling": (3, 2)}[kind]
    rand = lambda *s: torch.rand(*s, generator=g, dtype=f64)  # noqa: E731
    if kind == "diagonal":
        A, B, Q, R = (torch.diag_embed(lo + rand(batch, n)) for lo in (0.5, 0.1, 0.2, 0.2))
    else:
        A = torch.eye(n, dtype=f64) + 0.1 * torch.randn(batch, n, n, generator=g, dtype=f64)
        B = torch.randn(batch, n, m, generator=g, dtype=f64)
        M = torch.randn(batch, n, n, generator=g, dtype=f64)
        Q = M @ M.transpose(1, 2) + 0.2 * torch.eye(n, dtype=f64)
        R = torch.diag_embed(0.5 + rand(batch, m))
    return LQModel(A, B, Q, R, 0.1 * torch.randn(batch, n, generator=g, dtype=f64), 0.1 * torch.randn(batch, m, generator=g, dtype=f64))


@pytest.mark.parametrize("kind", ["pair", "diagonal", "doubling"])
def test_matches_the_policy_functions(kind: str) -> None:
    model = models(kind, 200, seed=1)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(200, model.A.shape[-1], generator=g, dtype=f64)
    u = torch.randn(200, model.B.shape[-1], generator=g, dtype=f64)
    expected = lq.log_likelihood(model, lq.solve(model), x, u, 3.0)
    assert torch.allclose(lq.boltzmann_log_likelihood(*model, x, u, 3.0), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("kind", ["pair", "diagonal", "doubling"])
def test_gradcheck_in_every_input(kind: str, fused: bool) -> None:
    # Diagonal models: perturbing an off-diagonal entry leaves the structure, so finite differences come from the general kernels.
    model = models(kind, 2, seed=3)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, model.A.shape[-1], generator=g, dtype=f64)
    u = torch.randn(2, model.B.shape[-1], generator=g, dtype=f64)
    inputs = tuple(t.clone().requires_grad_(True) for t in (*model, x, u))
    assert torch.autograd.gradcheck(lambda *t: lq.boltzmann_log_likelihood(*t, 2.0, fused=fused), inputs, eps=1e-6, atol=1e-5)


def _value_and_gradients(route: str, model: LQModel, x: torch.Tensor, u: torch.Tensor, w: torch.Tensor) -> list[torch.Tensor]:
    """log P and the gradient of sum_i w_i log P_i in every input, by one route: fused kernel, general kernels, or torch autograd."""
    inputs = [t.clone().requires_grad_(True) for t in (*model, x, u)]
    if route == "torch":  # the policy functions on solve_gain: torch operations, the DARE's own adjoint backward
        m = LQModel(*inputs[:6])
        logp = lq.log_likelihood(m, lq.solve(m), inputs[6], inputs[7], 3.0)
    else:
        logp = lq.boltzmann_log_likelihood(*inputs, 3.0, fused=route == "fused")
    (logp * w).sum().backward()
    return [logp.detach()] + [t.grad for t in inputs]  # type: ignore[misc]


@pytest.mark.parametrize("kind", ["pair", "diagonal", "doubling"])
def test_every_route_gives_the_same_values_and_gradients(kind: str) -> None:
    # 1,000 models through the fused kernel (the doubling structure has none: it falls back), the general kernels and torch autograd.
    model = models(kind, 1000, seed=7)
    g = torch.Generator().manual_seed(8)
    x = torch.randn(1000, model.A.shape[-1], generator=g, dtype=f64)
    u = torch.randn(1000, model.B.shape[-1], generator=g, dtype=f64)
    w = 0.5 + torch.rand(1000, generator=g, dtype=f64)
    fused, general, autograd = (_value_and_gradients(r, model, x, u, w) for r in ("fused", "general", "torch"))
    # As for the DARE against scipy: a nearly uncontrollable model (huge P) is judged loosely, the rest to 1e-9.
    P = lq.solve_dare(*model[:4])
    sound = P.flatten(1).abs().amax(1) / model.Q.flatten(1).abs().amax(1) < 1e4
    assert sound.float().mean() > 0.97
    for other in (general, autograd):
        assert torch.allclose(fused[0], other[0], rtol=1e-12, atol=1e-12)
        for G, H in zip(fused[1:], other[1:]):
            scale = H.flatten(1).abs().amax(1).clamp_min(1e-12)  # per model: its gradients span orders of magnitude
            rel = (G - H).flatten(1).abs().amax(1) / scale
            assert rel[sound].max() <= 1e-9 and rel.max() <= 1e-6


def test_broadcast_inputs_get_summed_gradients() -> None:
    # One shared A, Q, R and goal (as the tasks build them) against the same model expanded per row.
    model = models("pair", 5, seed=5)
    shared = LQModel(model.A[0], model.B, model.Q[0], model.R[0], model.x_goal[0], model.u_offset)
    x, u = torch.randn(5, 2, dtype=f64), torch.randn(5, 1, dtype=f64)
    A1 = shared.A.clone().requires_grad_(True)
    lq.boltzmann_log_likelihood(A1, *shared[1:], x, u, 2.0).sum().backward()
    A5 = shared.A.expand(5, 2, 2).clone().requires_grad_(True)
    lq.boltzmann_log_likelihood(A5, *shared[1:], x, u, 2.0).sum().backward()
    assert A1.grad is not None and A5.grad is not None
    assert torch.allclose(A1.grad, A5.grad.sum(0), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("fused", [True, False])
def test_a_diagonal_model_with_indefinite_R_raises_and_an_off_diagonal_entry_leaves_the_closed_form(fused: bool) -> None:
    model = models("diagonal", 4, seed=9)
    x, u = torch.zeros(4, 3, dtype=f64), torch.zeros(4, 3, dtype=f64)
    R = model.R.clone()
    R[2, 1, 1] = -1.0
    with pytest.raises(DareError, match=r"for 1 of 4 systems \(1 R not positive definite\); first: 2 "):
        lq.boltzmann_log_likelihood(*model[:3], R, *model[4:], x, u, 1.0, fused=fused)
    A = model.A.clone()
    A[1, 0, 2] = 0.05  # one coupled model: the whole batch goes the general way, with the same answer for the others
    mixed = lq.boltzmann_log_likelihood(A, *model[1:], x, u, 1.0, fused=fused)
    alone = lq.boltzmann_log_likelihood(*model, x, u, 1.0, fused=fused)
    assert torch.allclose(mixed[[0, 2, 3]], alone[[0, 2, 3]], rtol=1e-12, atol=0) and not torch.isclose(mixed[1], alone[1])


def test_a_model_without_a_stabilising_solution_raises() -> None:
    model = models("pair", 3, seed=6)
    B = model.B.clone()
    B[1] = 0.0
    A = model.A.clone()
    A[1] = 2.0 * torch.eye(2, dtype=f64)
    with pytest.raises(DareError, match=r"for 1 of 3 systems \(1 not stabilisable"):
        lq.boltzmann_log_likelihood(A, B, *model[2:], torch.zeros(3, 2, dtype=f64), torch.zeros(3, 1, dtype=f64), 1.0)


@pytest.mark.parametrize("kind", ["pair", "diagonal", "doubling"])
def test_a_rationality_per_sample_equals_one_call_per_sample_and_the_closed_form_in_beta(kind: str) -> None:
    model = models(kind, 6, seed=11)
    g = torch.Generator().manual_seed(12)
    m = model.B.shape[-1]
    x = torch.randn(6, model.A.shape[-1], generator=g, dtype=f64)
    u = torch.randn(6, m, generator=g, dtype=f64)
    scale = 0.05 + torch.rand(6, generator=g, dtype=f64)
    got = lq.scaled_boltzmann_log_likelihood(*model, x, u, 3.0, scale)
    one_by_one = torch.stack([lq.boltzmann_log_likelihood(*(t[i] for t in model), x[i], u[i], 3.0 * float(scale[i])) for i in range(6)])
    assert torch.allclose(got, one_by_one, rtol=1e-12, atol=1e-12)
    # log P_b = (m/2) log b + b q + c: q and c from beta = 1 and 2, any b from them
    l1, l2 = (lq.boltzmann_log_likelihood(*model, x, u, b) for b in (1.0, 2.0))
    q = l2 - l1 - 0.5 * m * torch.log(torch.tensor(2.0, dtype=f64))
    b = 3.0 * scale
    assert torch.allclose(got, 0.5 * m * b.log() + b * q + (l1 - q), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("kind", ["pair", "diagonal"])
def test_the_per_sample_rationality_has_the_gradient_of_finite_differences(kind: str) -> None:
    model = models(kind, 3, seed=13)
    g = torch.Generator().manual_seed(14)
    x = torch.randn(3, model.A.shape[-1], generator=g, dtype=f64)
    u = torch.randn(3, model.B.shape[-1], generator=g, dtype=f64)
    scale = (0.2 + torch.rand(3, generator=g, dtype=f64)).requires_grad_(True)
    B = model.B.clone().requires_grad_(True)
    offset = model.u_offset.clone().requires_grad_(True)
    f = lambda s, b, c: lq.scaled_boltzmann_log_likelihood(model.A, b, model.Q, model.R, model.x_goal, c, x, u, 2.0, s)  # noqa: E731
    assert torch.autograd.gradcheck(f, (scale, B, offset), eps=1e-6, atol=1e-5)
