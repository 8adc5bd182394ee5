"""Fitting f_phi by maximum likelihood of the human's commands (paper, eq. 3-4).

    max_phi  sum_episodes sum_t log P(uH_t | x_t; theta_t),   theta_t = f_phi(history before t)

with the closed-form LQ Boltzmann likelihood of the task, differentiated through the DARE by
its adjoint backward. Ground-truth theta, where the demos have it, is only *reported* (theta
error), never used for training.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, cast

import torch
from torch import Tensor

from midle_cli.errors import InvalidInputError
from midle_cli.identity import counts
from midle_cli.model.forms import RecurrentForm, form_of
from midle_cli.model.fphi import FPhi, FPhiBase
from midle_cli.model.sequences import Sequences
from midle_cli.tasks import Task, TaskState

SHARED = "shared"
"""The start of a fit whose episodes share one theta^_0 (the paper's)."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings."""

    epochs: int = 50
    """Passes over the training episodes (the paper trains 50)."""
    lr: float = 3e-3
    """Adam step size."""
    batch_size: int = 16
    """Episodes per mini-batch."""
    patience: int = 15
    """Stop after this many epochs without a better validation log-likelihood."""
    grad_clip: float = 1.0
    """Largest gradient norm per step."""
    seed: int = 0
    """Seed of the initial weights and the episode shuffling."""
    start: str = field(default=SHARED, metadata=counts(lambda c: c.start != SHARED))
    """shared (one theta^_0 for every episode) or episode (each episode a start of its own, inferred with the fit)."""


START_FORMS = (SHARED, "episode")
START_LR = 0.05
"""Adam step of the per-episode starts, in z (the logit of theta's share of its range). A start moves about this much per
epoch, so 50 epochs reach +-2.5, the span of the middle 85 % of the bounds. Measured on the lunar lander (seed 2 demos,
gradient-step form): 0.05 and 0.3 give per-episode starts of mean 0.867 and 0.875 (truth 0.896), slope 0.91 and 0.94
against the true starts: the fit does not hang on it."""


class EpisodeStarts:
    """Each episode's own start delta_i in z, for a set of episodes; ``offsets`` are what the model's start is moved by.

    The training episodes' deltas are centred (offset delta_i - mean delta), so the model's shared start stays their mean
    and is what a new person's episode starts from. The validation episodes' deltas are fitted to their own commands with
    f_phi held fixed, the way a new person's start would be, so early stopping compares like with like.
    """

    def __init__(self, episodes: int, outputs: int, centred: bool):
        self.delta = torch.zeros(episodes, outputs, requires_grad=True)
        self.centred = centred

    def offsets(self, index: Tensor | None = None) -> Tensor:
        """(B, outputs) offsets of the episodes at ``index`` (all where None)."""
        delta = self.delta - self.delta.mean(0) if self.centred else self.delta
        return delta if index is None else delta[index]


class EpochRecord(NamedTuple):
    """One row of the training curve (log-likelihoods are means per step)."""

    epoch: int
    train_loglik: float
    val_loglik: float
    theta_error: float  # NaN when the demos carry no true theta
    theta_error_reference: float  # the same for "theta stays at the fitted theta_0"


class Scores(NamedTuple):
    """Per-step log-likelihoods and predictions of a model on a batch of episodes."""

    loglik: Tensor  # (B, T), 0 where masked
    theta: Tensor  # (B, T, d) predicted theta_t
    scale: Tensor | None = None  # (B, T) predicted beta_hat_t / beta where the model has a confidence head


def score(model: FPhi, task: Task, seq: Sequences, start_offset: Tensor | None = None) -> Scores:
    """log P(uH_t | x_t; theta_t, beta_hat_t) for every step, theta_t (and beta_hat_t) predicted from the steps before t.

    ``start_offset`` (B, outputs) moves each episode's start (a recurrent f_phi fitted with a start per episode).
    """
    steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
    thetas, scales = model.with_scale(steps, start_offset)
    theta = thetas[:, :-1]  # (B, T, d): theta_0 .. theta_{T-1}
    scale = None if scales is None else scales[:, :-1]  # (B, T)
    if not bool(torch.isfinite(theta).all()):
        raise InvalidInputError(
            "training diverged: f_phi predicts non-finite theta; fix: lower --set fit.lr (e.g. 1e-3) or check the demos for outliers"
        )
    m = seq.mask
    state = TaskState(seq.x[m], torch.zeros(int(m.sum()), dtype=torch.int64), seq.goal[m])
    flat = task.log_likelihood(theta[m], state, seq.u_h[m], None if scale is None else scale[m])
    loglik = torch.zeros(m.shape, dtype=flat.dtype).masked_scatter(m, flat)
    return Scores(loglik, theta, scale)


def theta_errors(scores: Scores, seq: Sequences) -> tuple[float, float]:
    """(mean |theta^_t - theta_t|, same for theta^_0 held for all t) over valid steps; NaN without truth."""
    if seq.theta is None:
        return math.nan, math.nan
    m = seq.mask
    err = (scores.theta - seq.theta).abs()[m].mean()
    ref = (scores.theta[:, :1].expand_as(seq.theta) - seq.theta).abs()[m].mean()
    return float(err), float(ref)


def episode_theta_errors(scores: Scores, seq: Sequences) -> tuple[Tensor, Tensor]:
    """Per episode (B,): mean |theta^_t - theta_t| and the same for theta^_0 held; NaN without truth."""
    if seq.theta is None:
        nan = torch.full((seq.episodes,), float("nan"), dtype=torch.float64)
        return nan, nan
    steps = seq.mask.sum(1) * seq.theta.shape[-1]
    err = ((scores.theta - seq.theta).abs() * seq.mask[..., None]).sum((1, 2)) / steps
    ref = ((scores.theta[:, :1] - seq.theta).abs() * seq.mask[..., None]).sum((1, 2)) / steps
    return err, ref


def evaluate(
    model: FPhi, task: Task, seq: Sequences, start_offset: Tensor | None = None,
) -> tuple[float, tuple[float, float], Tensor]:
    """(mean log-likelihood per step, theta errors, per-episode mean log-likelihood (B,))."""
    model.eval()
    with torch.no_grad():
        s = score(model, task, seq, None if start_offset is None else start_offset.detach())
    per_episode = s.loglik.sum(1) / seq.mask.sum(1)
    return float(s.loglik.sum() / seq.mask.sum()), theta_errors(s, seq), per_episode


def _check_finite(value: float, epoch: int) -> None:
    if not math.isfinite(value):
        raise InvalidInputError(
            f"training diverged at epoch {epoch} (log-likelihood {value}); fix: lower --set fit.lr "
            "(e.g. 1e-3) or check the demos for outliers"
        )


def train(
    model: FPhiBase,
    task: Task,
    train_seq: Sequences,
    val_seq: Sequences,
    cfg: TrainConfig,
    progress: Callable[[EpochRecord], None] | None = None,
) -> tuple[dict[str, Any], list[EpochRecord], int]:
    """Fit with Adam and early stopping; returns (best weights, curve from epoch 0, best epoch).

    With ``cfg.start = "episode"`` every training episode also fits a start of its own (``EpisodeStarts``), and the
    model's ``episode_starts`` holds their theta_0 (E, d) at the best epoch.
    """
    if cfg.start not in START_FORMS:
        raise ValueError(f"start is '{cfg.start}', expected one of {', '.join(START_FORMS)}")
    if cfg.start == "episode" and not form_of(model.cfg.arch).recurrent:
        raise ValueError(f"a start per episode needs a recurrent form of f_phi, not {model.cfg.arch}")
    generator = torch.Generator().manual_seed(cfg.seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    starts = (EpisodeStarts(train_seq.episodes, model.cfg.outputs, True), EpisodeStarts(val_seq.episodes, model.cfg.outputs, False)) \
        if cfg.start == "episode" else None
    start_optimisers = [torch.optim.Adam([s.delta], lr=START_LR) for s in starts] if starts else []
    curve = [_record(model, task, train_seq, val_seq, 0, starts)]
    best_state, best_epoch, best_starts = copy.deepcopy(model.state_dict()), 0, _start_thetas(model, starts)
    if progress:
        progress(curve[0])
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        order = torch.randperm(train_seq.episodes, generator=generator)
        for batch in order.split(cfg.batch_size):
            part = train_seq.select(batch)
            s = score(model, task, part, None if starts is None else starts[0].offsets(batch))
            loss = -s.loglik.sum() / part.mask.sum()
            prior = model.penalty()
            if prior is not None:
                loss = loss + prior
            _check_finite(float(loss.detach()), epoch)
            optimiser.zero_grad()
            for opt in start_optimisers:
                opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimiser.step()
            if start_optimisers:
                start_optimisers[0].step()
        if starts is not None:
            _fit_validation_starts(model, task, val_seq, starts[1], start_optimisers[1])
        curve.append(_record(model, task, train_seq, val_seq, epoch, starts))
        if progress:
            progress(curve[-1])
        if curve[-1].val_loglik > curve[best_epoch].val_loglik:
            best_state, best_epoch, best_starts = copy.deepcopy(model.state_dict()), epoch, _start_thetas(model, starts)
        elif epoch - best_epoch >= cfg.patience:
            break
    model.load_state_dict(best_state)
    model.episode_starts = best_starts
    return best_state, curve, best_epoch


def _fit_validation_starts(model: FPhiBase, task: Task, val_seq: Sequences, starts: EpisodeStarts,
                           optimiser: torch.optim.Optimizer) -> None:
    """One Adam step of the validation episodes' own starts on their commands, f_phi held fixed."""
    model.eval()
    loss = -score(model, task, val_seq, starts.offsets()).loglik.sum() / val_seq.mask.sum()
    optimiser.zero_grad()
    (grad,) = torch.autograd.grad(loss, starts.delta)  # f_phi's weights get no gradient
    starts.delta.grad = grad
    optimiser.step()


def _start_thetas(model: FPhiBase, starts: tuple[EpisodeStarts, EpisodeStarts] | None) -> Tensor | None:
    """The training episodes' own theta_0 (E, d), None with a shared start."""
    if starts is None:
        return None
    recurrent = cast(RecurrentForm, model)  # train() refuses a start per episode for any other form
    with torch.no_grad():
        return recurrent.to_theta(recurrent.start_z() + starts[0].offsets()).detach().cpu()


def _record(model: FPhiBase, task: Task, train_seq: Sequences, val_seq: Sequences, epoch: int,
            starts: tuple[EpisodeStarts, EpisodeStarts] | None = None) -> EpochRecord:
    train_ll, _, _ = evaluate(model, task, train_seq, None if starts is None else starts[0].offsets())
    val_ll, (err, ref), _ = evaluate(model, task, val_seq, None if starts is None else starts[1].offsets())
    _check_finite(train_ll, epoch)
    _check_finite(val_ll, epoch)
    return EpochRecord(epoch, train_ll, val_ll, err, ref)
