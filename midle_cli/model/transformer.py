"""f_phi: a causal transformer that predicts the human's internal model theta_t from history.

Each step t is encoded by a 3-layer MLP of (x_t, uH_t, x_{t+1}) (paper, appendix C), given
relative to the current goal so that one model serves every goal of a sequence. A learned
start token stands in front of the sequence, so the output at position t has seen the start
token and steps 0..t-1 only:

    theta_0 = head(start)                       (before any observation)
    theta_{t+1} = head(start, step_0 .. step_t)  (after seeing step t)

The head maps into the task's theta bounds (a scaled sigmoid per entry, or a softmax for
beliefs). Attention keeps a key/value cache so that a robot can track theta online at a cost
per step that does not grow with the length of the history beyond the attention itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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
    """theta holds the first d of d + 1 probabilities."""
    d_model: int = 64
    """Width of the transformer."""
    n_heads: int = 4
    """Attention heads."""
    n_layers: int = 2
    """Transformer blocks."""
    d_ff: int = 128
    """Width of each block's feed-forward layer."""
    encoder_hidden: int = 64
    """Width of the per-step MLP encoder."""
    dropout: float = 0.0
    """Dropout inside the transformer (0 keeps small fits deterministic and exact)."""
    arch: str = "transformer"
    """transformer (theta_t read from the whole history by attention), rule (a learned update theta_{t+1} = theta_t + g(step_t, theta_t)),
    gradient (rule, g also reading the gradient of the human's prediction error at theta_t), gradient-step (that gradient alone,
    times a learned per-entry step) or bayes-step (a belief over a finite theta set moved by a fitted multiple of the evidence)."""
    confidence: float = 0.0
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


class KVCache(NamedTuple):
    """Keys and values of every block for the positions seen so far."""

    keys: list[Tensor]  # per block (B, heads, t, head_dim)
    values: list[Tensor]


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention where position t attends to positions <= t."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_heads = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.dropout = cfg.dropout

    def forward(self, h: Tensor, past: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """h (B, L, d_model) new positions; past keys/values (B, heads, t, hd) -> output, updated keys/values."""
        B, L, D = h.shape
        q, k, v = self.qkv(h).split(D, dim=-1)
        q, k, v = (z.view(B, L, self.n_heads, D // self.n_heads).transpose(1, 2) for z in (q, k, v))  # (B, heads, L, hd)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        t = k.shape[2] - L  # positions already in the cache
        # new position i (absolute t + i) may attend to absolute positions <= t + i
        allowed = torch.ones(L, k.shape[2], dtype=torch.bool, device=h.device).tril(diagonal=t)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, L, D)), (k, v)


class Block(nn.Module):
    """Pre-norm transformer block: attention then feed-forward, each with a residual."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.d_model), nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ff = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_ff), nn.GELU(), nn.Linear(cfg.d_ff, cfg.d_model), nn.Dropout(cfg.dropout))

    def forward(self, h: Tensor, past: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """One block over new positions (B, L, d_model) given the cached past."""
        a, kv = self.attn(self.ln1(h), past)
        h = h + a
        return h + self.ff(self.ln2(h)), kv


def sinusoid(positions: Tensor, d_model: int) -> Tensor:
    """Sinusoidal position codes: (L,) -> (L, d_model); they extend to any episode length."""
    i = torch.arange(0, d_model, 2, dtype=torch.float32, device=positions.device)
    angle = positions.float()[:, None] / torch.pow(10000.0, i / d_model)[None]
    code = torch.zeros(len(positions), d_model, device=positions.device)
    code[:, 0::2], code[:, 1::2] = torch.sin(angle), torch.cos(angle)
    return code


class LearningDynamicsModel(nn.Module):
    """f_phi(theta_0, x_{0:t+1}, uH_{0:t}) -> theta_{t+1}, for whole sequences or step by step."""

    feature_mean: Tensor
    feature_std: Tensor
    low: Tensor
    high: Tensor

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.encoder_hidden
        self.encoder = nn.Sequential(
            nn.Linear(cfg.step_features, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, cfg.d_model)
        )
        self.start = nn.Parameter(torch.zeros(cfg.d_model))
        self.episode_starts: Tensor | None = None  # set by a fit with a start per episode: each training episode's theta_0 (E, d)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_out = nn.LayerNorm(cfg.d_model)
        self.head = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_model), nn.GELU(), nn.Linear(cfg.d_model, cfg.outputs))
        # Standardisation of step features, set from the training data (buffers travel with the weights).
        self.register_buffer("feature_mean", torch.zeros(cfg.step_features))
        self.register_buffer("feature_std", torch.ones(cfg.step_features))
        self.register_buffer("low", torch.tensor(cfg.theta_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(cfg.theta_high, dtype=torch.float32))

    def features(self, x: Tensor, u_h: Tensor, x_next: Tensor, goal: Tensor) -> Tensor:
        """Standardised step features (..., 2n + m) from x_t, uH_t, x_{t+1} and the goal."""
        raw = torch.cat([x - goal, u_h, x_next - goal], dim=-1).float()
        return (raw - self.feature_mean) / self.feature_std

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

    def _run(self, h: Tensor, cache: KVCache | None) -> tuple[Tensor, KVCache]:
        keys, values = [], []
        for i, block in enumerate(self.blocks):
            past = (cache.keys[i], cache.values[i]) if cache is not None else None
            h, (k, v) = block(h, past)
            keys.append(k)
            values.append(v)
        return self.head(self.ln_out(h)), KVCache(keys, values)

    def raw(self, steps: Tensor, start_offset: Tensor | None = None) -> Tensor:
        """Head outputs (B, T + 1, outputs) for standardised steps (B, T, features), positions 0 .. T.

        ``start_offset`` (B, outputs) moves each episode's start (the recurrent forms alone: here theta_t
        is read afresh from the history at every t, so a start of its own would not carry over).
        """
        if start_offset is not None:
            raise ValueError("a start of each episode's own needs a recurrent f_phi (model_config.arch rule, gradient, gradient-step or bayes-step)")
        B, T, _ = steps.shape
        h = torch.cat([self.start.expand(B, 1, -1), self.encoder(steps)], dim=1)  # (B, T + 1, d_model)
        h = h + sinusoid(torch.arange(T + 1, device=steps.device), self.cfg.d_model)
        out, _ = self._run(h, None)
        return out

    def forward(self, steps: Tensor) -> Tensor:
        """thetas (B, T + 1, d) for standardised steps (B, T, features): theta_0 .. theta_T."""
        return self.to_theta(self.raw(steps))

    def with_scale(self, steps: Tensor, start_offset: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """thetas (B, T + 1, d) and the confidence head's share of beta (B, T + 1), None without the head, from one pass.

        ``start_offset`` (B, outputs), where given, moves each episode's start (see ``raw``).
        """
        if start_offset is None and self.cfg.confidence <= 0:
            return self(steps), None  # a form that redefines forward alone is still scored by its forward
        out = self.raw(steps, start_offset)
        return self.to_theta(out), self.to_scale(out)

    @property
    def cache_blocks(self) -> int:
        """Entries of ``KVCache.keys`` one model's cache holds (an ensemble joins its members' caches)."""
        return len(self.blocks)

    def begin(self, batch: int) -> tuple[Tensor, KVCache]:
        """Start tracking B episodes: (theta_0 (B, d), cache)."""
        h = self.start.expand(batch, 1, -1) + sinusoid(torch.zeros(1, dtype=torch.long, device=self.start.device), self.cfg.d_model)
        out, cache = self._run(h, None)
        return self.to_theta(out[:, 0]), cache

    def advance(self, cache: KVCache, step: Tensor) -> tuple[Tensor, KVCache]:
        """Feed one standardised step (B, features) -> (theta_{t+1} (B, d), cache)."""
        t = cache.keys[0].shape[2]
        h = self.encoder(step)[:, None] + sinusoid(torch.tensor([t], device=step.device), self.cfg.d_model)
        out, cache = self._run(h, cache)
        return self.to_theta(out[:, 0]), cache


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

