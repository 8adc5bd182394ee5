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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import torch
from torch import Tensor

from midle_cli.errors import InvalidInputError
from midle_cli.model.rule import GradientRuleModel
from midle_cli.model.sequences import Sequences
from midle_cli.model.transformer import LearningDynamicsModel
from midle_cli.tasks import Task, TaskState

if TYPE_CHECKING:
    from midle_cli.model.ensemble import ModelEnsemble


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


def score(model: LearningDynamicsModel | ModelEnsemble, task: Task, seq: Sequences) -> Scores:
    """log P(uH_t | x_t; theta_t, beta_hat_t) for every step, theta_t (and beta_hat_t) predicted from the steps before t."""
    steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
    thetas, scales = model.with_scale(steps)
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


def set_feature_scale(model: LearningDynamicsModel, seq: Sequences) -> None:
    """Standardise the model's step features with the training episodes' mean and std."""
    raw = torch.cat([seq.x - seq.goal, seq.u_h, seq.x_next - seq.goal], dim=-1)[seq.mask]
    model.feature_mean.copy_(raw.mean(0).float())
    model.feature_std.copy_(raw.std(0).clamp_min(1e-6).float())
    if isinstance(model, GradientRuleModel):  # G_t's spread over the training steps at mid-range theta
        steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)[seq.mask]
        mid = ((model.low + model.high) / 2).double().expand(steps.shape[0], -1)
        model.grad_std.fill_(1.0)
        with torch.no_grad():
            spread = model.prediction_gradient(mid, steps).std(0)
        model.grad_std.copy_(torch.where(spread > 1e-12, spread, torch.ones_like(spread)).float())  # an entry G never moves keeps 1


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


def evaluate(model: LearningDynamicsModel | ModelEnsemble, task: Task, seq: Sequences) -> tuple[float, tuple[float, float], Tensor]:
    """(mean log-likelihood per step, theta errors, per-episode mean log-likelihood (B,))."""
    model.eval()
    with torch.no_grad():
        s = score(model, task, seq)
    per_episode = s.loglik.sum(1) / seq.mask.sum(1)
    return float(s.loglik.sum() / seq.mask.sum()), theta_errors(s, seq), per_episode


def _check_finite(value: float, epoch: int) -> None:
    if not math.isfinite(value):
        raise InvalidInputError(
            f"training diverged at epoch {epoch} (log-likelihood {value}); fix: lower --set fit.lr "
            "(e.g. 1e-3) or check the demos for outliers"
        )


def train(
    model: LearningDynamicsModel,
    task: Task,
    train_seq: Sequences,
    val_seq: Sequences,
    cfg: TrainConfig,
    progress: Callable[[EpochRecord], None] | None = None,
) -> tuple[dict[str, Any], list[EpochRecord], int]:
    """Fit with Adam and early stopping; returns (best weights, curve from epoch 0, best epoch)."""
    generator = torch.Generator().manual_seed(cfg.seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    curve = [_record(model, task, train_seq, val_seq, 0)]
    best_state, best_epoch = copy.deepcopy(model.state_dict()), 0
    if progress:
        progress(curve[0])
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        order = torch.randperm(train_seq.episodes, generator=generator)
        for batch in order.split(cfg.batch_size):
            part = train_seq.select(batch)
            s = score(model, task, part)
            loss = -s.loglik.sum() / part.mask.sum()
            _check_finite(float(loss.detach()), epoch)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimiser.step()
        curve.append(_record(model, task, train_seq, val_seq, epoch))
        if progress:
            progress(curve[-1])
        if curve[-1].val_loglik > curve[best_epoch].val_loglik:
            best_state, best_epoch = copy.deepcopy(model.state_dict()), epoch
        elif epoch - best_epoch >= cfg.patience:
            break
    model.load_state_dict(best_state)
    return best_state, curve, best_epoch


def _record(model: LearningDynamicsModel, task: Task, train_seq: Sequences, val_seq: Sequences, epoch: int) -> EpochRecord:
    train_ll, _, _ = evaluate(model, task, train_seq)
    val_ll, (err, ref), _ = evaluate(model, task, val_seq)
    _check_finite(train_ll, epoch)
    _check_finite(val_ll, epoch)
    return EpochRecord(epoch, train_ll, val_ll, err, ref)
