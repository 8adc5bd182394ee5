"""What every form of f_phi shares: its config, the standardised step features, the start token and head, the bounds map.

f_phi(theta_0, x_{0:t+1}, uH_{0:t}) -> theta_{t+1}. Each form (model/forms/) reads the history its
own way, but all of them see a step t as the standardised features of (x_t - g, uH_t, x_{t+1} - g),
relative to the current goal g so that one model serves every goal of a sequence, and all of them
map raw outputs into the task's theta bounds with the same head:

    theta = low + (high - low) * sigmoid(out)     (box bounds)
    theta = softmax(out)[:d]                      (a goal belief theta over d + 1 goals)

A form answers for whole padded sequences (``raw``: positions 0 .. T) and step by step for a
robot tracking theta online (``begin`` / ``advance``, carrying the form's own typed state).
``FPhi`` is what the rest of the code calls, for one model or an ensemble alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from midle_cli.identity import counts
from midle_cli.model.sequences import Sequences


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of f_phi and what it is fitted to."""

    n: int
    """State dimension."""
    m: int
    """Command dimension."""
    theta_low: tuple[float, ...]
    """Lower bounds of theta."""
    theta_high: tuple[float, ...]
    """Upper bounds of theta."""
    simplex: bool = False
    """theta holds the first d of d + 1 probabilities (a goal belief)."""
    d_model: int = 64
    """Width of the transformer (and of every form's start token and head)."""
    n_heads: int = 4
    """Attention heads."""
    n_layers: int = 2
    """Transformer blocks."""
    d_ff: int = 128
    """Width of each block's feed-forward layer."""
    encoder_hidden: int = 64
    """Width of the per-step MLP encoder (and of the rule forms' MLP)."""
    dropout: float = 0.0
    """Dropout inside the transformer (0 keeps small fits deterministic and exact)."""
    arch: str = "transformer"
    """The form of f_phi, by its name in the forms registry (model/forms/)."""
    confidence: float = field(default=0.0, metadata=counts(lambda c: bool(c.confidence)))
    """Floor of a confidence head: f_phi also predicts the human's rationality beta_hat_t in [confidence * beta, beta] (0: no head)."""

    @property
    def d(self) -> int:
        """Number of theta entries."""
        return len(self.theta_low)

    @property
    def outputs(self) -> int:
        """Raw outputs per position: theta's (d, or d + 1 for a belief) and one more for the confidence head."""
        return self.d + int(self.simplex) + int(self.confidence > 0)

    @property
    def step_features(self) -> int:
        """Size of one encoded step (x_t - g, uH_t, x_{t+1} - g)."""
        return 2 * self.n + self.m


class FPhiBase(nn.Module):
    """The shared frame of every form: standardisation buffers, the bounds map, and (built by ``_add_head``) start and head."""

    feature_mean: Tensor
    feature_std: Tensor
    low: Tensor
    high: Tensor
    start: nn.Parameter
    ln_out: nn.LayerNorm
    head: nn.Sequential
    size = 1
    """Members: one model (an ensemble has K)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.episode_starts: Tensor | None = None  # set by a fit with a start per episode: each training episode's theta_0 (E, d)
        # standardisation of step features, set from the training data (buffers travel with the weights)
        self.register_buffer("feature_mean", torch.zeros(cfg.step_features))
        self.register_buffer("feature_std", torch.ones(cfg.step_features))
        self.register_buffer("low", torch.tensor(cfg.theta_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(cfg.theta_high, dtype=torch.float32))

    def _add_head(self) -> None:
        """The learned start token and the head that maps a width-d_model vector to raw outputs (a form calls it where its draws fall)."""
        d = self.cfg.d_model
        self.start = nn.Parameter(torch.zeros(d))
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, self.cfg.outputs))

    # ---- features and the bounds map -------------------------------------------------
    def features(self, x: Tensor, u_h: Tensor, x_next: Tensor, goal: Tensor) -> Tensor:
        """Standardised step features (..., 2n + m) from x_t, uH_t, x_{t+1} and the goal."""
        raw = torch.cat([x - goal, u_h, x_next - goal], dim=-1).float()
        return (raw - self.feature_mean) / self.feature_std

    def set_feature_scale(self, seq: Sequences) -> None:
        """Standardise the step features with the training episodes' mean and std."""
        raw = torch.cat([seq.x - seq.goal, seq.u_h, seq.x_next - seq.goal], dim=-1)[seq.mask]
        self.feature_mean.copy_(raw.mean(0).float())
        self.feature_std.copy_(raw.std(0).clamp_min(1e-6).float())

    def to_theta(self, out: Tensor) -> Tensor:
        """Map head outputs into the theta bounds: (..., outputs) -> (..., d), float64."""
        out = out[..., : self.cfg.d + int(self.cfg.simplex)]  # the confidence output, if any, is last
        if self.cfg.simplex:
            theta = torch.softmax(out, dim=-1)[..., :-1]
        else:
            theta = self.low + (self.high - self.low) * torch.sigmoid(out)
        return theta.double()

    def to_scale(self, out: Tensor) -> Tensor | None:
        """The confidence head's share of beta, (..., outputs) -> (...) in [confidence, 1], float64; None without the head."""
        floor = self.cfg.confidence
        if floor <= 0:
            return None
        return (floor + (1.0 - floor) * torch.sigmoid(out[..., -1])).double()

    # ---- whole sequences --------------------------------------------------------------
    def raw(self, steps: Tensor, start_offset: Tensor | None = None) -> Tensor:
        """Head outputs (B, T + 1, outputs) for standardised steps (B, T, features), positions 0 .. T.

        ``start_offset`` (B, outputs) moves each episode's start (recurrent forms only).
        """
        raise NotImplementedError

    def forward(self, steps: Tensor) -> Tensor:
        """thetas (B, T + 1, d) for standardised steps (B, T, features): theta_0 .. theta_T."""
        return self.to_theta(self.raw(steps))

    def with_scale(self, steps: Tensor, start_offset: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """thetas (B, T + 1, d) and the confidence head's share of beta (B, T + 1), None without the head, from one pass."""
        if start_offset is None and self.cfg.confidence <= 0:
            return self(steps), None  # a form (or a test's stand-in) that redefines forward alone is scored by its forward
        out = self.raw(steps, start_offset)
        return self.to_theta(out), self.to_scale(out)

    def member(self, k: int) -> FPhiBase:
        """Member k of a one-member model: the model itself."""
        if k != 0:
            raise IndexError(f"a single model has member 0 only, asked for {k}")
        return self

    def member_thetas(self, steps: Tensor) -> Tensor:
        """The members' thetas (1, B, T + 1, d): one member."""
        return self(steps)[None]

    # ---- online tracking --------------------------------------------------------------
    def begin(self, batch: int) -> tuple[Tensor, Any]:
        """Start tracking B episodes: (theta_0 (B, d), the form's state)."""
        raise NotImplementedError

    def advance(self, state: Any, step: Tensor) -> tuple[Tensor, Any]:
        """Feed one standardised step (B, features) -> (theta_{t+1} (B, d), the form's state)."""
        raise NotImplementedError

    def repeat_state(self, state: Any, k: int) -> Any:
        """The state with each episode repeated k times (episode-major), for a planner's sampled candidates."""
        return state.repeat(k)

    def gains(self) -> Tensor | None:
        """The fitted step along the evidence per theta entry (d,) where the form has one (negative: it runs against it); else None."""
        return None

    def penalty(self) -> Tensor | None:
        """A term the fit adds to its loss per step (a prior on some weights); None: the likelihood alone."""
        return None

    def use_task(self, task: Any) -> None:
        """Read the task's constants from now on (a fine-tune on demos of other constants); forms that read none ignore it."""


class FPhi(Protocol):
    """f_phi as fitted, one model or an ensemble answering as its members' mean: what stages, robots and reports call."""

    @property
    def cfg(self) -> ModelConfig: ...
    @property
    def size(self) -> int: ...
    def member(self, k: int) -> FPhiBase: ...
    def features(self, x: Tensor, u_h: Tensor, x_next: Tensor, goal: Tensor) -> Tensor: ...
    def __call__(self, steps: Tensor) -> Tensor: ...
    def with_scale(self, steps: Tensor, start_offset: Tensor | None = None) -> tuple[Tensor, Tensor | None]: ...
    def member_thetas(self, steps: Tensor) -> Tensor: ...
    def begin(self, batch: int) -> tuple[Tensor, Any]: ...
    def advance(self, state: Any, step: Tensor) -> tuple[Tensor, Any]: ...
    def repeat_state(self, state: Any, k: int) -> Any: ...
    def eval(self) -> Any: ...
    def parameters(self, recurse: bool = True) -> Any: ...
    def state_dict(self, *args: Any, **kwargs: Any) -> Any: ...
    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any: ...
    def cpu(self) -> Any: ...
    def to(self, *args: Any, **kwargs: Any) -> Any: ...
