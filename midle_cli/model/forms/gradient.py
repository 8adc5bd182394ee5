"""f_phi as a learner that moves along the gradient of the human's own prediction error.

Every gradient learner of the dynamics moves theta along

    G_t = -grad_theta || x^_{t+1}(theta_t; x_t, uH_t) - x_{t+1} ||^2      (the task's predict)

The ``gradient`` form gives a learned rule that quantity, standardised per entry, as an input of its
MLP and through a linear gain, in theta's units:

    theta_{t+1} = clip(theta_t + (high - low) * (mlp(step_t, theta_t, G_t) + gain * G_t))

A robot's correction changes x_{t+1} and so G_t in the way it changes the human's learning, whether
or not the demos showed corrections of that size: an MLP alone must learn that product of residual
and command from the demos, and extrapolates it poorly. The MLP's last layer and the gain start at
0, so theta stays at theta_0 until training moves it. The ``gradient-step`` form keeps the gain alone:

    theta_{t+1} = clip(theta_t + (high - low) * gain * G_t)

a gradient learner whose step per entry and start are fitted. The prediction-error learners (and
any learner that descends the human's one-step prediction error with a fixed diagonal
preconditioner) are members of that family; learners of another rule are outside it. Without the
MLP no drift of theta can be learnt from the demos alone: every change follows from how x_{t+1}
answered the command.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from midle_cli.errors import UsageError
from midle_cli.model.forms.rule import EDGE, RecurrentForm
from midle_cli.model.fphi import ModelConfig
from midle_cli.model.sequences import Sequences
from midle_cli.tasks import Task, TaskState

Predictor = Callable[[Tensor, Tensor, Tensor], Tensor]
"""The human's one-step prediction in the goal's frame: (theta (B, d), x_t - x_g (B, n), uH_t (B, m)) -> x^_{t+1} - x_g (B, n)."""


def goal_relative_predictor(task: Task) -> Predictor:
    """The task's ``predict`` in the goal's frame (the frame of f_phi's step features): x^' - x_g from x - x_g with x_g = 0."""

    def predict(theta: Tensor, x_rel: Tensor, u_h: Tensor) -> Tensor:
        zeros = torch.zeros_like(x_rel)
        return task.predict(theta, TaskState(x_rel, torch.zeros(x_rel.shape[0], dtype=torch.long), zeros), u_h)

    return predict


class LocalGradient(torch.autograd.Function):
    """grad_theta of a scalar error(theta, raw), differentiable in theta and raw through a graph of this step alone.

    Differentiating the gradient where theta carries the whole episode's graph makes autograd walk
    that history at every step (quadratic in the episode's length); here the second derivatives are
    taken on fresh leaves of this step and handed back as vector-Jacobian products.
    """

    @staticmethod
    def forward(ctx: Any, theta: Tensor, raw: Tensor, error: Callable[[Tensor, Tensor], Tensor]) -> Tensor:  # noqa: D102
        with torch.enable_grad():
            th = theta.detach().requires_grad_(True)
            rw = raw.detach().requires_grad_(raw.requires_grad)
            (grad,) = torch.autograd.grad(error(th, rw), th, create_graph=True)
        ctx.local, ctx.error = (th, rw, grad), error
        ctx.save_for_backward(theta, raw)
        return grad.detach()

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:  # noqa: D102
        if torch.is_grad_enabled():  # a derivative of this derivative: rebuilt on the inputs themselves, whole graph and all
            theta, raw = ctx.saved_tensors
            wrt = torch.zeros_like(theta, requires_grad=True)
            (grad,) = torch.autograd.grad(ctx.error(theta + wrt, raw), wrt, create_graph=True)
            th, rw = theta, raw
        else:
            th, rw, grad = ctx.local
        wanted = [v for v in (th, rw) if v.requires_grad]
        parts = iter(torch.autograd.grad(grad, wanted, grad_out, retain_graph=True, create_graph=torch.is_grad_enabled(),
                                         allow_unused=True))
        d_theta, d_raw = (next(parts) if v.requires_grad else None for v in (th, rw))
        return d_theta, d_raw, None


class GradientForm(RecurrentForm):
    """f_phi as a learned update rule that also reads the gradient of the human's prediction error at theta_t."""

    grad_std: Tensor

    def __init__(self, cfg: ModelConfig, task: Task):
        super().__init__(cfg)
        if cfg.simplex:
            raise ValueError("the gradient forms of f_phi need theta in box bounds, not a goal belief over a simplex")
        self.predictor = goal_relative_predictor(task)
        self.register_buffer("grad_std", torch.ones(cfg.d))  # set from the training steps with the feature scale
        self._add_terms()

    def _add_terms(self) -> None:
        """The gain on G_t and the rule's MLP (the form's own weights, after the shared head's)."""
        self.gain = nn.Parameter(torch.zeros(self.cfg.d))
        self._add_rule()

    def _add_rule(self) -> None:
        cfg, h = self.cfg, self.cfg.encoder_hidden
        nn.Linear(cfg.step_features + cfg.d, h)  # drawn and dropped: the rule's first layer before it read G_t (same draws as before)
        middle, last = nn.Linear(h, h), nn.Linear(h, cfg.outputs)
        nn.init.zeros_(last.weight)  # before training theta_t = theta_0
        nn.init.zeros_(last.bias)
        first = nn.Linear(cfg.step_features + 2 * cfg.d, h)  # step, theta and G_t
        self.rule = nn.Sequential(first, nn.GELU(), middle, nn.GELU(), last)

    def gains(self) -> Tensor | None:
        """The gain on G_t per entry."""
        return self.gain.detach().double()

    def use_task(self, task: Task) -> None:
        """Predict with this task's constants from now on."""
        self.predictor = goal_relative_predictor(task)

    def set_feature_scale(self, seq: Sequences) -> None:
        """The step features' scale, then G_t's spread over the training steps at mid-range theta."""
        super().set_feature_scale(seq)
        steps = self.features(seq.x, seq.u_h, seq.x_next, seq.goal)[seq.mask]
        mid = ((self.low + self.high) / 2).double().expand(steps.shape[0], -1)
        self.grad_std.fill_(1.0)
        with torch.no_grad():
            spread = self.prediction_gradient(mid, steps).std(0)
        self.grad_std.copy_(torch.where(spread > 1e-12, spread, torch.ones_like(spread)).float())  # an entry G never moves keeps 1

    def prediction_gradient(self, theta: Tensor, step: Tensor) -> Tensor:
        """G_t (B, d) in the units of the training steps' spread, for theta_t (B, d) and standardised steps (B, features).

        Differentiable in theta and the step where grad mode is on and they carry a graph
        (training, or a planner differentiating through f_phi); a detached value otherwise.
        """
        n, m = self.cfg.n, self.cfg.m
        raw = step.double() * self.feature_std.double() + self.feature_mean.double()

        def error(th: Tensor, rw: Tensor) -> Tensor:
            return (self.predictor(th, rw[:, :n], rw[:, n:n + m]) - rw[:, n + m:]).square().sum()

        if torch.is_grad_enabled() and (theta.requires_grad or raw.requires_grad):
            grad = LocalGradient.apply(theta.double(), raw, error)
        else:
            with torch.enable_grad():
                th = theta.detach().double().requires_grad_(True)
                (grad,) = torch.autograd.grad(error(th, raw.detach()), th)
        return -grad / self.grad_std.double()

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        d = self.cfg.d
        theta = self.to_theta(z)  # (B, d) float64
        width = (self.high - self.low).double()
        G = self.prediction_gradient(theta, step)
        scaled = 2.0 * (theta - self.low) / width - 1.0
        out = self.rule(torch.cat([step, scaled.float(), G.float()], dim=-1))  # (B, outputs)
        theta_next = theta + width * (out[:, :d].double() + self.gain.double() * G)
        share = ((theta_next - self.low) / width).clamp(EDGE, 1.0 - EDGE)  # no gradient at the clip: a straight-through one taught worse
        return torch.cat([torch.logit(share).float(), z[:, d:] + out[:, d:]], dim=-1)  # the confidence coordinate, if any, moves as in rule


class GradientStepForm(GradientForm):
    """f_phi as a gradient learner of unknown step: theta_{t+1} = clip(theta_t + (high - low) * gain * G_t)."""

    def _add_terms(self) -> None:
        """The gain alone moves theta: no rule."""
        self.gain = nn.Parameter(torch.zeros(self.cfg.d))

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        theta = self.to_theta(z)  # (B, d) float64
        width = (self.high - self.low).double()
        theta_next = theta + width * self.gain.double() * self.prediction_gradient(theta, step)
        share = ((theta_next - self.low) / width).clamp(EDGE, 1.0 - EDGE)
        return torch.cat([torch.logit(share).float(), z[:, self.cfg.d:]], dim=-1)  # a confidence coordinate, if any, stays at its start


def check_goal_frame(task: Task, seq: Sequences, source: str, form: str) -> None:
    """Refuse a gradient form where the human's prediction differs in the goal's frame on these steps.

    f_phi's step features are relative to the goal, so a gradient form predicts x' - x_g from
    x - x_g; that equals the task's own prediction where the dynamics do not depend on where the
    goal is (the arm) or the goal is the origin (the lander).
    """
    fix = "fix: --set fit.arch=rule"
    theta = torch.tensor([(lo + hi) / 2 for lo, hi in zip(task.layout.low, task.layout.high)], dtype=torch.float64)
    x, u_h, goal = seq.x[seq.mask], seq.u_h[seq.mask], seq.goal[seq.mask]
    theta = theta.expand(x.shape[0], -1)
    try:
        absolute = task.predict(theta, TaskState(x, torch.zeros(x.shape[0], dtype=torch.long), goal), u_h) - goal
    except NotImplementedError:
        raise UsageError(f"fit.arch={form}: in task {task.name} theta does not enter the human's prediction of the next state, "
                         f"so there is no prediction error to follow; {fix}") from None
    gap = float((absolute - goal_relative_predictor(task)(theta, x - goal, u_h)).abs().max()) if x.shape[0] else 0.0
    if gap > 1e-9:
        raise UsageError(f"fit.arch={form}: {source}: task {task.name}'s prediction of the next state depends on where the goal is "
                         f"(it moves by {gap:.3g} in the goal's frame), which f_phi's goal-relative steps do not show; {fix}")
