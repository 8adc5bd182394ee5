"""f_phi as a learned update rule: theta_{t+1} = theta_t + g_phi(step_t, theta_t).

Every gradient learner moves theta by a step that depends on the observed step (x_t, uH_t,
x_{t+1}) and on theta_t itself (the prediction error is computed under the learner's own
model), so theta_t is a recurrence over the history. The recurrent forms make that recurrence
their structure, in the unbounded coordinates z that the head's map puts into theta's bounds:

    z_0     = head(start)                     theta_t = bounds(z_t)
    z_{t+1} = z_t + g_phi(step_t, theta_t)    (the rule form: g_phi an MLP whose last layer starts at 0,
                                               so theta stays at theta_0 until training moves it)

The online state is z itself, so each step costs one small MLP. With a confidence head
(``ModelConfig.confidence``) z holds one more coordinate, the rationality's share, carried by
the same recurrence. Every recurrent form can start each episode from a start of its own
(``start_offset``: z_0 + delta_i), which the fit's ``start = "episode"`` gives every training episode.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from midle_cli.model.forms.transformer import transformer_layers
from midle_cli.model.fphi import FPhiBase, ModelConfig

EDGE = 1e-4
"""A box-bounded theta kept this share of its range inside the bounds, where the sigmoid of z is still invertible."""


class RuleState(NamedTuple):
    """A recurrent form's online state: z_t (B, outputs)."""

    z: Tensor

    def repeat(self, k: int) -> RuleState:
        """Each episode's z repeated k times (episode-major)."""
        return RuleState(self.z.repeat_interleave(k, 0))

    def first_of(self, k: int) -> RuleState:
        """The first of each episode's k copies (the inverse of repeat)."""
        return RuleState(self.z[::k])


class RecurrentForm(FPhiBase):
    """A form whose theta_t carries over from theta_0 by a recurrence ``_step`` over the observed steps."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        # The recurrent forms draw their first weights after the transformer's layers, as they did when they were built on the
        # transformer, so that every fit keeps the numbers it had; the layers themselves are not kept.
        transformer_layers(cfg)
        self._add_head()

    def _z0(self, batch: int) -> Tensor:
        return self.head(self.ln_out(self.start)).expand(batch, -1)  # (B, d or d + 1)

    def start_z(self) -> Tensor:
        """z_0 (outputs,): the start every episode shares before an offset of its own."""
        return self._z0(1)[0]

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        """z_{t+1} from z_t and the standardised step (B, features)."""
        raise NotImplementedError

    def _initial(self, z: Tensor) -> Tensor:
        """The state at t = 0 from z_0 (B, outputs): z_0 itself (a form with a state of its own beyond theta appends it)."""
        return z

    def raw(self, steps: Tensor, start_offset: Tensor | None = None) -> Tensor:
        """z_0 .. z_T (B, T + 1, outputs) for standardised steps (B, T, features), each episode's z_0 moved by ``start_offset`` (B, outputs)."""
        z = self._z0(steps.shape[0])
        if start_offset is not None:
            z = z + start_offset
        z = self._initial(z)
        zs = [z]
        for t in range(steps.shape[1]):
            z = self._step(z, steps[:, t])
            zs.append(z)
        return torch.stack(zs, dim=1)

    def begin(self, batch: int) -> tuple[Tensor, RuleState]:
        """Start tracking B episodes: (theta_0 (B, d), z_0)."""
        z = self._initial(self._z0(batch))
        return self.to_theta(z), RuleState(z)

    def advance(self, state: RuleState, step: Tensor) -> tuple[Tensor, RuleState]:
        """Feed one standardised step (B, features) -> (theta_{t+1} (B, d), z_{t+1})."""
        z = self._step(state.z, step)
        return self.to_theta(z), RuleState(z)

    def state_at(self, state: RuleState, theta: Tensor) -> RuleState:
        """The state holding ``theta`` (B, d) in box bounds, kept EDGE inside them; a confidence coordinate, if any, is kept."""
        low, high = self.low.double(), self.high.double()
        share = ((theta - low) / (high - low)).clamp(EDGE, 1.0 - EDGE)
        return RuleState(torch.cat([torch.logit(share).to(state.z.dtype), state.z[:, self.cfg.d:]], dim=-1))


class RuleForm(RecurrentForm):
    """f_phi(theta_0, x_{0:t+1}, uH_{0:t}) -> theta_{t+1} by a learned recurrent update of theta (module docstring)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        out, h = cfg.outputs, cfg.encoder_hidden
        first, middle, last = nn.Linear(cfg.step_features + cfg.d, h), nn.Linear(h, h), nn.Linear(h, out)
        nn.init.zeros_(last.weight)  # before training theta_t = theta_0: no change is learnt by chance
        nn.init.zeros_(last.bias)
        self.rule = nn.Sequential(first, nn.GELU(), middle, nn.GELU(), last)

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        theta = self.to_theta(z).float()
        scaled = theta if self.cfg.simplex else 2.0 * (theta - self.low) / (self.high - self.low) - 1.0  # each entry in [-1, 1]
        return z + self.rule(torch.cat([step, scaled], dim=-1))
