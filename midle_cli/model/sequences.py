"""Episodes as padded tensors: the form in which f_phi is fitted and scored."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor


class Sequences(NamedTuple):
    """A batch of episodes padded to the longest; every field (B, T, ...)."""

    x: Tensor  # (B, T, n) x_t
    u_h: Tensor  # (B, T, m) the human's command
    x_next: Tensor  # (B, T, n) x_{t+1}
    goal: Tensor  # (B, T, n)
    mask: Tensor  # (B, T) bool: the step exists
    theta: Tensor | None  # (B, T, d) the true theta_t, where known (simulated learners)

    @property
    def episodes(self) -> int:
        """Number of episodes B."""
        return int(self.x.shape[0])

    def select(self, index: Tensor) -> Sequences:
        """The episodes at ``index`` (a 1-D index tensor)."""
        return Sequences._make(None if v is None else v[index] for v in self)


def pad_episodes(columns: dict[str, np.ndarray], lengths: list[int]) -> Sequences:
    """Split frame-major columns (N, k) into episodes of ``lengths`` and pad them to (B, T, k).

    ``columns`` holds x, u_h, x_next, goal and optionally theta, frames of one episode
    contiguous and in time order.
    """
    B, T = len(lengths), max(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    mask = torch.zeros(B, T, dtype=torch.bool)
    for b, k in enumerate(lengths):
        mask[b, :k] = True
    rows = torch.from_numpy(np.concatenate([np.arange(s, s + k) for s, k in zip(starts, lengths)]))

    def padded(name: str) -> Tensor:
        values = torch.as_tensor(np.asarray(columns[name], dtype=np.float64))
        out = torch.zeros(B, T, values.shape[-1], dtype=torch.float64)
        out[mask] = values[rows]
        return out

    theta = padded("theta") if "theta" in columns else None
    return Sequences(padded("x"), padded("u_h"), padded("x_next"), padded("goal"), mask, theta)
