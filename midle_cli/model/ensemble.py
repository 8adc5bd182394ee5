"""An ensemble of K f_phi members, each fitted to a bootstrap resample of the training episodes.

The members' spread stands for what the demos leave the learning dynamics uncertain about:

    theta^_t      = (1/K) sum_k f_phi_k(history before t)          (the robot's belief)
    spread_t      = std_k f_phi_k(history before t)                (the members' disagreement)

The ensemble answers the same calls as one member (``features``, ``forward``, ``begin``,
``advance``) with the members' mean, so every robot that tracks theta online with f_phi tracks
the mean. Members share one standardisation of the step features (the full training set's),
so one feature vector feeds them all. The teaching MDP instead draws one member per episode
(``begin_members`` / ``advance_members``): the robot plans against each plausible model in turn.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from midle_cli.model.fphi import FPhiBase, ModelConfig
from midle_cli.model.sequences import Sequences
from midle_cli.model.train import EpochRecord, TrainConfig, train
from midle_cli.tasks import Task

BOOTSTRAP_STREAM = 7_919  # offset of the resampling streams from the fit seed, apart from the weights' and shuffling's


class EnsembleState(NamedTuple):
    """Every member's online state, in member order."""

    members: tuple[Any, ...]


class ModelEnsemble(nn.Module):
    """K members of f_phi answering as their mean."""

    def __init__(self, members: Sequence[FPhiBase]):
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.members = nn.ModuleList(members)
        self.cfg: ModelConfig = members[0].cfg

    @property
    def size(self) -> int:
        """Number of members K."""
        return len(self.members)

    def member(self, k: int) -> FPhiBase:
        """Member k."""
        out: FPhiBase = self.members[k]  # type: ignore[assignment]
        return out

    def features(self, x: Tensor, u_h: Tensor, x_next: Tensor, goal: Tensor) -> Tensor:
        """Standardised step features (..., 2n + m), shared by every member."""
        return self.member(0).features(x, u_h, x_next, goal)

    def member_thetas(self, steps: Tensor) -> Tensor:
        """Every member's thetas (K, B, T + 1, d) for standardised steps (B, T, features)."""
        return torch.stack([self.member(k)(steps) for k in range(self.size)])

    def forward(self, steps: Tensor) -> Tensor:
        """The members' mean thetas (B, T + 1, d): theta^_0 .. theta^_T."""
        return self.member_thetas(steps).mean(0)

    def with_scale(self, steps: Tensor, start_offset: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """The members' mean thetas (B, T + 1, d) and mean confidence share of beta (B, T + 1), None without the head."""
        if start_offset is not None:
            raise ValueError("an ensemble is scored from its members' own starts; a start offset applies to one model")
        thetas, scales = zip(*(self.member(k).with_scale(steps) for k in range(self.size)))
        scale = None if scales[0] is None else torch.stack(scales).mean(0)
        return torch.stack(thetas).mean(0), scale

    def begin(self, batch: int) -> tuple[Tensor, EnsembleState]:
        """Start tracking B episodes with every member: (mean theta_0 (B, d), the members' states)."""
        thetas, states = zip(*(self.member(k).begin(batch) for k in range(self.size)))
        return torch.stack(thetas).mean(0), EnsembleState(tuple(states))

    def advance(self, state: EnsembleState, step: Tensor) -> tuple[Tensor, EnsembleState]:
        """Feed one standardised step (B, features) to every member -> (mean theta_{t+1} (B, d), the members' states)."""
        out = [self.member(k).advance(part, step) for k, part in enumerate(state.members)]
        return torch.stack([theta for theta, _ in out]).mean(0), EnsembleState(tuple(s for _, s in out))

    def repeat_state(self, state: EnsembleState, k: int) -> EnsembleState:
        """Every member's state with each episode repeated k times."""
        return EnsembleState(tuple(self.member(i).repeat_state(s, k) for i, s in enumerate(state.members)))

    def begin_members(self, assign: Tensor) -> tuple[Tensor, list[Any]]:
        """Start episodes, episode i run by member assign[i] (B,): (theta_0 (B, d), one state per member, None if unused)."""
        theta = torch.zeros(assign.shape[0], self.cfg.d, dtype=torch.float64)
        caches: list[Any] = []
        for k in range(self.size):
            rows = (assign == k).nonzero()[:, 0]
            if len(rows) == 0:
                caches.append(None)
                continue
            theta[rows], cache = self.member(k).begin(len(rows))
            caches.append(cache)
        return theta, caches

    def advance_members(self, assign: Tensor, caches: list[Any], step: Tensor) -> tuple[Tensor, list[Any]]:
        """Feed one step (B, features), each episode to its own member: (theta_{t+1} (B, d), the updated states)."""
        theta = torch.zeros(assign.shape[0], self.cfg.d, dtype=torch.float64)
        out: list[Any] = []
        for k, cache in enumerate(caches):
            if cache is None:
                out.append(None)
                continue
            rows = (assign == k).nonzero()[:, 0]
            theta[rows], cache = self.member(k).advance(cache, step[rows])
            out.append(cache)
        return theta, out


def bootstrap(episodes: int, seed: int, k: int) -> Tensor:
    """Member k's resample: ``episodes`` indices drawn with replacement (sorted), from its own stream."""
    generator = torch.Generator().manual_seed(seed + BOOTSTRAP_STREAM + k)
    return torch.randint(episodes, (episodes,), generator=generator).sort().values


def fit_members(
    make: Callable[[int], FPhiBase], task: Task, train_seq: Sequences, val_seq: Sequences, cfg: TrainConfig, k: int,
    progress: Callable[[int, EpochRecord], None] | None = None,
) -> tuple[ModelEnsemble, list[list[EpochRecord]], list[int]]:
    """Fit K members, member i made by ``make(i)`` with seed cfg.seed + i on its bootstrap resample of the training episodes.

    Returns the ensemble, each member's curve and each member's best epoch. Every member is
    validated on the same held-out episodes.
    """
    members, curves, bests = [], [], []
    for i in range(k):
        model = make(i)
        resample = train_seq.select(bootstrap(train_seq.episodes, cfg.seed, i))
        report = (lambda r, i=i: progress(i, r)) if progress else None
        mcfg = dataclasses.replace(cfg, seed=cfg.seed + i)
        _, curve, best = train(model, task, resample, val_seq, mcfg, report)
        members.append(model)
        curves.append(curve)
        bests.append(best)
    return ModelEnsemble(members), curves, bests


def spread(thetas: Tensor) -> Tensor:
    """Members' standard deviation (population, K in the denominator) of stacked thetas (K, ...) -> (...)."""
    return thetas.std(0, correction=0) if thetas.shape[0] > 1 else torch.zeros_like(thetas[0])
