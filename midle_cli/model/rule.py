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

The ``gradient`` form gives g_phi the quantity every gradient learner of the dynamics moves
along: the gradient, at theta_t, of the human's own one-step prediction error

    G_t = -grad_theta || x^_{t+1}(theta_t; x_t, uH_t) - x_{t+1} ||^2      (the task's predict)

standardised per entry, as an input of the MLP and through a linear gain, in theta's units:

    theta_{t+1} = clip(theta_t + (high - low) * (mlp(step_t, theta_t, G_t) + gain * G_t))

A robot's correction changes x_{t+1} and so G_t in the way it changes the human's learning,
whether or not the demos showed corrections of that size: the MLP alone must learn that
product of residual and command from the demos, and extrapolates it poorly. Both the MLP's last
layer and the gain start at 0, so theta stays at theta_0 until training moves it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from midle_cli.model.transformer import KVCache, LearningDynamicsModel, ModelConfig
from midle_cli.tasks import Task, TaskState

ARCHS = ("rule", "gradient", "transformer")
Predictor = Callable[[Tensor, Tensor, Tensor], Tensor]
"""The human's one-step prediction in the goal's frame: (theta (B, d), x_t - x_g (B, n), uH_t (B, m)) -> x^_{t+1} - x_g (B, n)."""
EDGE = 1e-4
"""The gradient form keeps theta this share of its range inside the bounds, where the sigmoid of z is still invertible."""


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


class GradientRuleModel(LearnedRuleModel):
    """f_phi as a learned update rule that also reads the gradient of the human's prediction error at theta_t."""

    grad_std: Tensor

    def __init__(self, cfg: ModelConfig, predictor: Predictor):
        super().__init__(cfg)
        if cfg.simplex:
            raise ValueError("the gradient form of f_phi needs theta in box bounds, not a belief over a simplex")
        self.predictor = predictor
        first = self.rule[0]
        assert isinstance(first, nn.Linear)
        self.rule[0] = nn.Linear(first.in_features + cfg.d, first.out_features)  # step, theta and G_t
        self.gain = nn.Parameter(torch.zeros(cfg.d))
        self.register_buffer("grad_std", torch.ones(cfg.d))  # set from the training steps with the feature scale

    def prediction_gradient(self, theta: Tensor, step: Tensor) -> Tensor:
        """G_t (B, d) in the units of the training steps' spread, for theta_t (B, d) and standardised steps (B, features).

        Differentiable in theta and the step where grad mode is on and they carry a graph
        (training, or a planner differentiating through f_phi); a detached value otherwise.
        """
        n, m = self.cfg.n, self.cfg.m
        raw = step.double() * self.feature_std.double() + self.feature_mean.double()
        x_rel, u_h, x_next_rel = raw[:, :n], raw[:, n:n + m], raw[:, n + m:]
        keep = torch.is_grad_enabled() and (theta.requires_grad or step.requires_grad)
        with torch.enable_grad():
            wrt = torch.zeros_like(theta, dtype=torch.float64, requires_grad=True)  # the partial in theta alone
            th = (theta.double() if keep else theta.detach().double()) + wrt
            error = (self.predictor(th, x_rel, u_h) - x_next_rel).square().sum()  # the step carries a graph only where keep
            (grad,) = torch.autograd.grad(error, wrt, create_graph=keep)
        return -grad / self.grad_std.double()

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        d = self.cfg.d
        theta = self.to_theta(z)  # (B, d) float64
        width = (self.high - self.low).double()
        G = self.prediction_gradient(theta, step)
        scaled = 2.0 * (theta - self.low) / width - 1.0
        out = self.rule(torch.cat([step, scaled.float(), G.float()], dim=-1))  # (B, outputs)
        theta_next = theta + width * (out[:, :d].double() + self.gain.double() * G)
        share = ((theta_next - self.low) / width).clamp(EDGE, 1.0 - EDGE)  # no gradient at the clip: a straight-through one taught worse (README)
        return torch.cat([torch.logit(share).float(), z[:, d:] + out[:, d:]], dim=-1)  # the confidence coordinate, if any, moves as in rule


def goal_relative_predictor(task: Task) -> Predictor:
    """The task's ``predict`` in the goal's frame (the frame of f_phi's step features): x^' - x_g from x - x_g with x_g = 0."""

    def predict(theta: Tensor, x_rel: Tensor, u_h: Tensor) -> Tensor:
        zeros = torch.zeros_like(x_rel)
        return task.predict(theta, TaskState(x_rel, torch.zeros(x_rel.shape[0], dtype=torch.long), zeros), u_h)

    return predict


def build_model(cfg: ModelConfig, predictor: Predictor | None = None) -> LearningDynamicsModel:
    """A fresh f_phi of the architecture ``cfg.arch`` names (the gradient form needs the task's ``predictor``)."""
    if cfg.arch not in ARCHS:
        raise ValueError(f"model_config.arch is '{cfg.arch}', expected one of {', '.join(ARCHS)}")
    if cfg.arch == "gradient":
        if predictor is None:
            raise ValueError("model_config.arch is 'gradient', which needs the task's one-step prediction; none was given")
        return GradientRuleModel(cfg, predictor)
    return LearnedRuleModel(cfg) if cfg.arch == "rule" else LearningDynamicsModel(cfg)
