"""f_phi as a learned update rule: theta_{t+1} = theta_t + g_phi(step_t, theta_t).

Every gradient learner moves theta by a step that depends on the observed step (x_t, uH_t,
x_{t+1}) and on theta_t itself (the prediction error is computed under the learner's own
model), so theta_t is a recurrence over the history. This form of f_phi makes that recurrence
its structure: an MLP g_phi reads the standardised step with the current estimate and returns
the change of theta's unbounded coordinates z, which the head's map puts into the theta bounds
as the transformer's does:

    z_0     = head(start)                     theta_t = bounds(z_t)
    z_{t+1} = z_t + g_phi(step_t, theta_t)    (g_phi's last layer starts at 0: theta stays at theta_0)

The cache of online tracking is z itself (one entry), so each step costs one small MLP. With
a confidence head (``ModelConfig.confidence``) z holds one more coordinate, the rationality's
share, carried by the same recurrence.
Fitted by the same maximum likelihood of the human's commands as the transformer.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from midle_cli.model.transformer import KVCache, LearningDynamicsModel, ModelConfig

ARCHS = ("rule", "transformer")


class LearnedRuleModel(LearningDynamicsModel):
    """f_phi(theta_0, x_{0:t+1}, uH_{0:t}) -> theta_{t+1} by a learned recurrent update of theta."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.blocks = nn.ModuleList()  # the rule replaces attention and the step encoder; start token and head stay
        self.encoder = nn.Sequential()
        out, h = cfg.outputs, cfg.encoder_hidden
        first, middle, last = nn.Linear(cfg.step_features + cfg.d, h), nn.Linear(h, h), nn.Linear(h, out)
        nn.init.zeros_(last.weight)  # before training theta_t = theta_0: no change is learnt by chance
        nn.init.zeros_(last.bias)
        self.rule = nn.Sequential(first, nn.GELU(), middle, nn.GELU(), last)

    @property
    def cache_blocks(self) -> int:
        """The cache holds one entry: the current z."""
        return 1

    def _z0(self, batch: int) -> Tensor:
        return self.head(self.ln_out(self.start)).expand(batch, -1)  # (B, d or d + 1)

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        """z_{t+1} (B, d') from z_t and the standardised step (B, features)."""
        theta = self.to_theta(z).float()
        scaled = theta if self.cfg.simplex else 2.0 * (theta - self.low) / (self.high - self.low) - 1.0  # each entry in [-1, 1]
        return z + self.rule(torch.cat([step, scaled], dim=-1))

    def raw(self, steps: Tensor) -> Tensor:
        """z_0 .. z_T (B, T + 1, outputs) for standardised steps (B, T, features)."""
        z = self._z0(steps.shape[0])
        zs = [z]
        for t in range(steps.shape[1]):
            z = self._step(z, steps[:, t])
            zs.append(z)
        return torch.stack(zs, dim=1)

    def begin(self, batch: int) -> tuple[Tensor, KVCache]:
        """Start tracking B episodes: (theta_0 (B, d), cache holding z_0)."""
        z = self._z0(batch)
        return self.to_theta(z), KVCache([z], [z[:, :0]])

    def advance(self, cache: KVCache, step: Tensor) -> tuple[Tensor, KVCache]:
        """Feed one standardised step (B, features) -> (theta_{t+1} (B, d), cache holding z_{t+1})."""
        z = self._step(cache.keys[0], step)
        return self.to_theta(z), KVCache([z], [z[:, :0]])


def build_model(cfg: ModelConfig) -> LearningDynamicsModel:
    """A fresh f_phi of the architecture ``cfg.arch`` names."""
    if cfg.arch not in ARCHS:
        raise ValueError(f"model_config.arch is '{cfg.arch}', expected one of {', '.join(ARCHS)}")
    return LearnedRuleModel(cfg) if cfg.arch == "rule" else LearningDynamicsModel(cfg)
