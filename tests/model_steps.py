"""Random encoded steps and online tracking, shared by the tests of both forms of f_phi."""

from __future__ import annotations

import torch


def random_steps(B: int, T: int, features: int, seed: int = 0) -> torch.Tensor:
    """(B, T, features) standard-normal step features, the same for a seed."""
    return torch.randn(B, T, features, generator=torch.Generator().manual_seed(seed))


def online_thetas(model: torch.nn.Module, steps: torch.Tensor) -> torch.Tensor:
    """theta_0 .. theta_T tracked one step at a time through the model's cache, stacked as (B, T + 1, d)."""
    theta, cache = model.begin(steps.shape[0])
    online = [theta]
    for t in range(steps.shape[1]):
        theta, cache = model.advance(cache, steps[:, t])
        online.append(theta)
    return torch.stack(online, 1)
