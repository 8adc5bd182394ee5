"""The stages benchmark's clock of the math core: it times the core's calls without changing a value or a gradient."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import script

from midle_cli import lq

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def probe():
    return script(ROOT / "benchmarks" / "stage_probe.py")  # a fresh module: a fresh CLOCK for each test


def _systems(N: int = 6) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(3)
    f64 = torch.float64
    A = (torch.eye(2, dtype=f64) + 0.2 * torch.rand(N, 2, 2, generator=g, dtype=f64)).requires_grad_()
    B = (0.5 + torch.rand(N, 2, 1, generator=g, dtype=f64)).requires_grad_()
    Q = torch.eye(2, dtype=f64).expand(N, 2, 2)
    R = (1.0 + torch.rand(N, 1, 1, generator=g, dtype=f64)).requires_grad_()
    return A, B, Q, R


def test_a_timed_solve_gives_the_same_values_and_gradients_bit_for_bit(probe) -> None:
    A, B, Q, R = _systems()
    timed = probe.timed(lq.solve_dare)
    P, P_ref = timed(A, B, Q, R), lq.solve_dare(A, B, Q, R)
    w = torch.arange(4.0, dtype=torch.float64).reshape(2, 2)
    grads = torch.autograd.grad((P * w).sum(), (A, B, R))
    grads_ref = torch.autograd.grad((P_ref * w).sum(), (A, B, R))
    assert torch.equal(P, P_ref) and all(torch.equal(a, b) for a, b in zip(grads, grads_ref))
    assert probe.CLOCK.calls == 1 and probe.CLOCK.seconds["forward"] > 0 and probe.CLOCK.seconds["backward"] > 0


def test_the_timed_node_passes_gradcheck_and_a_repeated_backward(probe) -> None:
    A, B, Q, R = _systems(3)
    timed = probe.timed(lq.solve_dare)
    assert torch.autograd.gradcheck(lambda a, b: timed(a, b, Q, R[:1].detach().expand(3, 1, 1)), (A, B))


def test_calls_inside_a_timed_call_are_not_counted_again(probe) -> None:
    A, B, Q, R = _systems()
    inner = probe.timed(lq.solve_dare)
    outer = probe.timed(lambda *m: inner(*m) * 2.0)
    outer(A, B, Q, R).sum().backward()
    assert probe.CLOCK.calls == 1
    without_grad = probe.timed(lq.solve_dare)
    with torch.no_grad():
        without_grad(A, B, Q, R)
    assert probe.CLOCK.calls == 2
