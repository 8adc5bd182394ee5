"""The paper's form of f_phi: a causal transformer that reads theta_t from the whole history.

Each step t is encoded by a 3-layer MLP of its features (paper, appendix C). A learned start
token stands in front of the sequence, so the output at position t has seen the start token and
steps 0..t-1 only:

    theta_0     = head(start)                       (before any observation)
    theta_{t+1} = head(start, step_0 .. step_t)     (after seeing step t)

Attention keeps a key/value cache, so a robot tracking theta online pays per step for the
attention over the history seen so far and nothing more.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from midle_cli.model.fphi import FPhiBase, ModelConfig


class KVCache(NamedTuple):
    """Keys and values of every block for the positions seen so far: the transformer's online state."""

    keys: list[Tensor]  # per block (B, heads, t, head_dim)
    values: list[Tensor]

    def repeat(self, k: int) -> KVCache:
        """Each episode's cache repeated k times (episode-major)."""
        return KVCache([v.repeat_interleave(k, 0) for v in self.keys], [v.repeat_interleave(k, 0) for v in self.values])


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


def transformer_layers(cfg: ModelConfig) -> tuple[nn.Sequential, nn.ModuleList]:
    """The step encoder (a 3-layer MLP) and the transformer blocks, freshly initialised."""
    h = cfg.encoder_hidden
    encoder = nn.Sequential(nn.Linear(cfg.step_features, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, cfg.d_model))
    return encoder, nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))


def sinusoid(positions: Tensor, d_model: int) -> Tensor:
    """Sinusoidal position codes: (L,) -> (L, d_model); they extend to any episode length."""
    i = torch.arange(0, d_model, 2, dtype=torch.float32, device=positions.device)
    angle = positions.float()[:, None] / torch.pow(10000.0, i / d_model)[None]
    code = torch.zeros(len(positions), d_model, device=positions.device)
    code[:, 0::2], code[:, 1::2] = torch.sin(angle), torch.cos(angle)
    return code


class TransformerForm(FPhiBase):
    """f_phi(theta_0, x_{0:t+1}, uH_{0:t}) -> theta_{t+1} by causal attention over the history."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.encoder, self.blocks = transformer_layers(cfg)
        self._add_head()

    def _run(self, h: Tensor, cache: KVCache | None) -> tuple[Tensor, KVCache]:
        keys, values = [], []
        for i, block in enumerate(self.blocks):
            past = (cache.keys[i], cache.values[i]) if cache is not None else None
            h, (k, v) = block(h, past)
            keys.append(k)
            values.append(v)
        return self.head(self.ln_out(h)), KVCache(keys, values)

    def raw(self, steps: Tensor, start_offset: Tensor | None = None) -> Tensor:
        """Head outputs (B, T + 1, outputs) for standardised steps (B, T, features), positions 0 .. T."""
        if start_offset is not None:
            raise ValueError("a start of each episode's own needs a recurrent form of f_phi: here theta_t is read afresh from the "
                             "history at every t, so a start of its own would not carry over")
        B, T, _ = steps.shape
        h = torch.cat([self.start.expand(B, 1, -1), self.encoder(steps)], dim=1)  # (B, T + 1, d_model)
        h = h + sinusoid(torch.arange(T + 1, device=steps.device), self.cfg.d_model)
        out, _ = self._run(h, None)
        return out

    def begin(self, batch: int) -> tuple[Tensor, KVCache]:
        """Start tracking B episodes: (theta_0 (B, d), cache)."""
        h = self.start.expand(batch, 1, -1) + sinusoid(torch.zeros(1, dtype=torch.long, device=self.start.device), self.cfg.d_model)
        out, cache = self._run(h, None)
        return self.to_theta(out[:, 0]), cache

    def advance(self, state: KVCache, step: Tensor) -> tuple[Tensor, KVCache]:
        """Feed one standardised step (B, features) -> (theta_{t+1} (B, d), cache)."""
        t = state.keys[0].shape[2]
        h = self.encoder(step)[:, None] + sinusoid(torch.tensor([t], device=step.device), self.cfg.d_model)
        out, cache = self._run(h, state)
        return self.to_theta(out[:, 0]), cache
