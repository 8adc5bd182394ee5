"""Where a batch of episodes takes its random numbers.

``Draws.shared(seed)`` draws whole batches from one stream (fast: simulate, evaluate);
``Draws.blocks(seeds)`` stacks several such batches, one stream each (evaluate's planners run every seed at once).
``Draws.per_row(seeds)`` gives every row (episode, environment) a stream of its own, so an
episode's numbers do not depend on how many others run beside it: the batched teaching
environment then matches the same environments stepped one at a time.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

DTYPE = torch.float64


class Draws:
    """Random draws for a batch; every call returns a tensor whose first dimension is the batch."""

    def __init__(self, generators: Sequence[torch.Generator], shared: bool):
        self.generators = list(generators)
        self.is_shared = shared

    @classmethod
    def shared(cls, seed: int) -> Draws:
        """One stream for the whole batch."""
        return cls([torch.Generator().manual_seed(seed)], shared=True)

    @classmethod
    def blocks(cls, seeds: Sequence[int]) -> Draws:
        """Equal blocks of rows, each drawn from a shared stream of its own: block i gives the numbers ``shared(seeds[i])`` would."""
        return cls([torch.Generator().manual_seed(int(s)) for s in seeds], shared=True)

    @classmethod
    def per_row(cls, seeds: Sequence[int]) -> Draws:
        """One stream per row, seeded from ``seeds``."""
        return cls([torch.Generator().manual_seed(int(s)) for s in seeds], shared=False)

    @classmethod
    def of(cls, source: Draws | torch.Generator) -> Draws:
        """Wrap a bare generator as a shared stream."""
        return source if isinstance(source, Draws) else cls([source], shared=True)

    def _rows(self, rows: int) -> list[torch.Generator]:
        if len(self.generators) != rows:
            raise ValueError(f"per-row draws hold {len(self.generators)} streams, asked for {rows} rows")
        return self.generators

    def _block(self, rows: int) -> int:
        if rows % len(self.generators):
            raise ValueError(f"{len(self.generators)} blocks of draws cannot share {rows} rows equally")
        return rows // len(self.generators)

    def normal(self, rows: int, *shape: int) -> Tensor:
        """Standard normal draws, (rows, *shape), float64."""
        if self.is_shared:
            k = self._block(rows)
            return torch.cat([torch.randn(k, *shape, generator=g, dtype=DTYPE) for g in self.generators])
        return torch.stack([torch.randn(*shape, generator=g, dtype=DTYPE) for g in self._rows(rows)])

    def uniform(self, rows: int, *shape: int) -> Tensor:
        """U(0, 1) draws, (rows, *shape), float64."""
        if self.is_shared:
            k = self._block(rows)
            return torch.cat([torch.rand(k, *shape, generator=g, dtype=DTYPE) for g in self.generators])
        return torch.stack([torch.rand(*shape, generator=g, dtype=DTYPE) for g in self._rows(rows)])

    def categorical(self, probs: Tensor) -> Tensor:
        """One index per row drawn from (rows, K) probabilities: (rows,) int64."""
        if self.is_shared:
            k = self._block(probs.shape[0])
            return torch.cat([torch.multinomial(probs[i * k : (i + 1) * k], 1, generator=g)[:, 0] for i, g in enumerate(self.generators)])
        gens = self._rows(probs.shape[0])
        return torch.cat([torch.multinomial(probs[i : i + 1], 1, generator=g)[:, 0] for i, g in enumerate(gens)])
