"""Plain baselines the benchmarks compare against: scipy one system at a time, Python loops."""

from __future__ import annotations

import numpy as np
import scipy.linalg as sl
import torch

from midle_cli.tasks.lunar_lander import LunarLander


def random_lander_like_systems(N: int, seed: int) -> tuple[torch.Tensor, ...]:
    """N random stabilisable 2x2 systems with one input (lander-sized), Q = I, R = 5."""
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(2, dtype=torch.float64) + 0.3 * torch.randn(N, 2, 2, generator=g, dtype=torch.float64)
    B = torch.randn(N, 2, 1, generator=g, dtype=torch.float64)
    B[:, 1] = B[:, 1].abs() + 0.1  # keeps every pair (A, B) comfortably controllable
    Q = torch.eye(2, dtype=torch.float64).expand(N, 2, 2)
    R = torch.full((N, 1, 1), 5.0, dtype=torch.float64)
    return A, B, Q, R


def lander_models(N: int, seed: int) -> tuple[torch.Tensor, ...]:
    """The lunar lander's internal models: A = [[1, 0.2], [0, 1]], B = [0, b], b ~ U(0.05, 1.5), Q = I, R = 5."""
    g = torch.Generator().manual_seed(seed)
    b = 0.05 + 1.45 * torch.rand(N, generator=g, dtype=torch.float64)
    A = torch.tensor([[1.0, 0.2], [0.0, 1.0]], dtype=torch.float64).expand(N, 2, 2)
    B = torch.stack([torch.zeros_like(b), b], -1)[:, :, None]
    return A, B, torch.eye(2, dtype=torch.float64).expand(N, 2, 2), torch.full((N, 1, 1), 5.0, dtype=torch.float64)


def diagonal_systems(N: int, n: int, seed: int) -> tuple[torch.Tensor, ...]:
    """N diagonal systems (the arm's, goal and preference tasks' structure): a ~ U(0.5, 1.5), b ~ U(0.05, 1), q, r ~ U(0.1, 1.1)."""
    g = torch.Generator().manual_seed(seed)
    a, b, q, r = (lo + w * torch.rand(N, n, generator=g, dtype=torch.float64) for lo, w in ((0.5, 1.0), (0.05, 0.95), (0.1, 1.0), (0.1, 1.0)))
    return tuple(torch.diag_embed(x) for x in (a, b, q, r))


def random_systems(N: int, n: int, m: int, seed: int) -> tuple[torch.Tensor, ...]:
    """N random (n states, m inputs) systems for the general doubling path: A near I, Q = I, R = I."""
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(n, dtype=torch.float64) + 0.3 * torch.randn(N, n, n, generator=g, dtype=torch.float64)
    B = torch.randn(N, n, m, generator=g, dtype=torch.float64)
    return A, B, torch.eye(n, dtype=torch.float64).expand(N, n, n), torch.eye(m, dtype=torch.float64).expand(N, m, m)


def scipy_dare_loop(A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor) -> np.ndarray:
    """scipy.linalg.solve_discrete_are, one system at a time."""
    a, b, q, r = (x.numpy() for x in (A, B, Q, R))
    return np.stack([sl.solve_discrete_are(a[i], b[i], q[i], r[i]) for i in range(len(a))])


def simulate_loop(task: LunarLander, eta: float, episodes: int, seed: int) -> np.ndarray:
    """Lunar-lander demos with the prediction-error learner, one episode and one step at a time."""
    rng = np.random.default_rng(seed)
    A, B_star = np.array(task.A), np.array(task.B_star)
    Q, R = np.diag(task.Q), np.array([[task.R]])
    low, high = task.layout.low[0], task.layout.high[0]
    thetas = np.empty((episodes, task.steps))
    for e in range(episodes):
        x = rng.uniform(task.demo_x0_low, task.demo_x0_high)
        b_omega = task.theta_0[0]  # the human learns B_omega; B_psi = 0 is known
        for t in range(task.steps):
            thetas[e, t] = b_omega
            B = np.array([[task.B_0[0]], [b_omega]])
            P = sl.solve_discrete_are(A, B, Q, R)
            S = R + B.T @ P @ B
            K = np.linalg.solve(S, B.T @ P @ A)
            u_h = -K @ x + rng.standard_normal(1) / np.sqrt(2 * task.beta * S[0, 0])
            a = np.clip(task.assist_scale * rng.standard_normal(1), -task.action_bound, task.action_bound)
            u = u_h + 0.5 * a
            x_next = A @ x + B_star * u
            error = A @ x + B[:, 0] * u_h - x_next  # the human's one-step prediction error
            b_omega = float(np.clip(b_omega - eta * 2.0 * error[1] * u_h[0], low, high))
            x = x_next
    return thetas
