"""f_phi as a structured learner meant to hold beyond one family of simulated people.

A person who learns a dynamics model from its errors moves theta along the gradient of their own
one-step prediction error, but people differ in how: some step less as they gain experience, some
drift back towards what they believed at first, some take steps of about one size whatever the
error (a sign or robust step). This form writes those variations as a few interpretable terms and
leaves the rest to a small residual that starts at zero and is shrunk towards it:

    G_t         = -grad_theta || x^_{t+1}(theta_t; x_t, uH_t) - x_{t+1} ||^2 / spread    (as the gradient forms)
    n_t, e_t    = steps seen / T,  mean G^2 seen / T                                    (its own state: experience)
    rate_t      = softplus(a + b n_t + c e_t)                                           (per entry; b = c = 0 at first)
    sat(G)      = G / (1 + |G| / s),   s = softplus(sigma)                              (large s: linear; small: a sign step)
    theta_{t+1} = clip(theta_t + (high - low) (rate_t sat(G_t) + lambda (theta_0 - theta_t) + r(step_t, theta_t, G_t)))

with lambda = softplus(l) >= 0 (at first about 0) and r an MLP whose last layer starts at 0. The
rate is positive: the structured step never runs against the error gradient (a fitted negative
gain is how the plain gradient-step form fails on a learner outside its family), and whatever the
people do that these terms cannot say, r learns. r's weights have a standard normal prior: the fit
adds ||w||^2 / (2 N) to its loss per step (N the training steps), the MAP estimate under that prior.

The prediction-error learner is a member (b = c = 0, s -> inf, lambda = 0, r = 0); the decaying,
forgetting, Huber and sign learners are near members; the Kalman learner's shrinking gain is
approximated by the evidence term. Theta in box bounds, no confidence head; fitted best with
``fit.start = "episode"``, so each person's own theta_0 is the one forgotten towards.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from midle_cli.model.forms.gradient import GradientForm
from midle_cli.model.forms.rule import EDGE
from midle_cli.model.fphi import ModelConfig
from midle_cli.model.sequences import Sequences
from midle_cli.tasks import Task

EXPERIENCE = 2
"""Entries of the form's own state beyond theta and theta_0: steps seen and evidence seen, each over the episode length."""


class AdaptiveForm(GradientForm):
    """A gradient learner whose step adapts with experience, saturates, forgets towards theta_0, plus a shrunk residual."""

    steps_seen: Tensor

    def __init__(self, cfg: ModelConfig, task: Task):
        if cfg.confidence > 0:
            raise ValueError("the adaptive form of f_phi takes no confidence head")
        super().__init__(cfg, task)
        self.register_buffer("steps_seen", torch.tensor(float(task.steps)))  # T: experience is counted in episodes
        self.prior_steps = 1.0  # N of the residual's prior, set from the training steps with the feature scale

    def _add_terms(self) -> None:
        """The rate's three weights, the saturation and the forgetting per entry, and the residual MLP."""
        d = self.cfg.d
        self.rate = nn.Parameter(torch.zeros(d))  # a: softplus(0) = 0.69 of G's spread per step at first
        self.rate_by_steps = nn.Parameter(torch.zeros(d))  # b
        self.rate_by_evidence = nn.Parameter(torch.zeros(d))  # c
        self.saturation = nn.Parameter(torch.full((d,), 4.0))  # sigma: s = softplus(4) = 4.0 spreads, about linear
        self.forgetting = nn.Parameter(torch.full((d,), -8.0))  # l: lambda = softplus(-8) = 3e-4, about none
        self._add_rule()

    def set_feature_scale(self, seq: Sequences) -> None:
        """The gradient forms' scales, and the number of training steps the residual's prior is weighed against."""
        super().set_feature_scale(seq)
        self.prior_steps = float(seq.mask.sum().clamp_min(1))

    def gains(self) -> Tensor | None:
        """The rate at the start of an episode per entry: positive by construction."""
        return F.softplus(self.rate.detach().double())

    def penalty(self) -> Tensor | None:
        """||w||^2 / (2 N) of the residual MLP's weights: a standard normal prior, per training step."""
        return sum((p.square().sum() for p in self.rule.parameters()), torch.zeros(())) / (2.0 * self.prior_steps)

    def _initial(self, z: Tensor) -> Tensor:
        """The state at t = 0: z_0, the episode's own theta_0 (as z) and no experience."""
        d = self.cfg.d
        return torch.cat([z, z[:, :d], torch.zeros(z.shape[0], EXPERIENCE, dtype=z.dtype)], dim=-1)

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        d = self.cfg.d
        theta, theta0 = self.to_theta(z[:, :d]), self.to_theta(z[:, d:2 * d])  # (B, d) float64
        steps, evidence = z[:, 2 * d:2 * d + 1].double(), z[:, 2 * d + 1:].double()  # (B, 1)
        width = (self.high - self.low).double()
        G = self.prediction_gradient(theta, step)  # (B, d)
        rate = F.softplus(self.rate.double() + self.rate_by_steps.double() * steps + self.rate_by_evidence.double() * evidence)
        s = F.softplus(self.saturation.double())
        scaled = 2.0 * (theta - self.low) / width - 1.0
        residual = self.rule(torch.cat([step, scaled.float(), G.float()], dim=-1))[:, :d].double()
        delta = rate * G / (1.0 + G.abs() / s) + F.softplus(self.forgetting.double()) * (theta0 - theta) / width + residual
        share = ((theta + width * delta - self.low) / width).clamp(EDGE, 1.0 - EDGE)
        seen = torch.cat([steps + 1.0 / self.steps_seen, evidence + G.square().mean(-1, keepdim=True) / self.steps_seen], dim=-1)
        return torch.cat([torch.logit(share).float(), z[:, d:2 * d], seen.float()], dim=-1)
