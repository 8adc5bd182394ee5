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
layer and the gain start at 0, so theta stays at theta_0 until training moves it. The
``gradient-step`` form keeps the gain alone (no MLP): a gradient learner whose step per entry
and start are fitted.

The ``bayes-step`` form is the same idea for a belief over a finite set of thetas (goal
influence): the log-odds move by a fitted multiple of the evidence log P(u_t | x_t; theta_k).

Every recurrent form can start each episode from a start of its own (``start_offset``, z_0 + delta_i):
the fit's ``start = "episode"`` gives every training episode one, so people who began with
different beliefs need not share one hedged theta_0.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from midle_cli.model.transformer import KVCache, LearningDynamicsModel, ModelConfig
from midle_cli.tasks import Task, TaskState

ARCHS = ("rule", "gradient", "gradient-step", "bayes-step", "transformer")
GRADIENT_ARCHS = ("gradient", "gradient-step")
"""The forms that read the gradient of the human's prediction error (they need the task's prediction)."""
RECURRENT_ARCHS = ("rule", *GRADIENT_ARCHS, "bayes-step")
"""The forms whose theta_t carries over from theta_0 (a start of each episode's own is meaningful there)."""
Predictor = Callable[[Tensor, Tensor, Tensor], Tensor]
"""The human's one-step prediction in the goal's frame: (theta (B, d), x_t - x_g (B, n), uH_t (B, m)) -> x^_{t+1} - x_g (B, n)."""
Evidence = Callable[[Tensor, Tensor], Tensor]
"""A Bayesian learner's evidence from a step in the goal's frame: (x_t - x_g (B, n), x_{t+1} - x_g (B, n)) -> log P(u_t | x_t; theta_k) (B, K)."""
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

    def start_z(self) -> Tensor:
        """z_0 (outputs,): the start every episode shares before an offset of its own."""
        return self._z0(1)[0]

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        """z_{t+1} (B, d') from z_t and the standardised step (B, features)."""
        theta = self.to_theta(z).float()
        scaled = theta if self.cfg.simplex else 2.0 * (theta - self.low) / (self.high - self.low) - 1.0  # each entry in [-1, 1]
        return z + self.rule(torch.cat([step, scaled], dim=-1))

    def raw(self, steps: Tensor, start_offset: Tensor | None = None) -> Tensor:
        """z_0 .. z_T (B, T + 1, outputs) for standardised steps (B, T, features), each episode's z_0 moved by ``start_offset`` (B, outputs)."""
        z = self._z0(steps.shape[0])
        if start_offset is not None:
            z = z + start_offset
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


class GradientStepModel(GradientRuleModel):
    """f_phi as a gradient learner of unknown step: theta_{t+1} = clip(theta_t + (high - low) * gain * G_t).

    The prediction-error learners (and any learner that descends the human's one-step prediction
    error with a fixed diagonal preconditioner) are members of this family, so a fit identifies
    their step per entry and their start; learners of another rule (threshold, likelihood) are
    outside it. Without the MLP, no drift of theta can be learnt from the demos alone: every
    change of theta follows from how x_{t+1} answered the command. The MLP's weights stay in the
    model (zero, unused), so the form shares the gradient form's storage.
    """

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        theta = self.to_theta(z)  # (B, d) float64
        width = (self.high - self.low).double()
        theta_next = theta + width * self.gain.double() * self.prediction_gradient(theta, step)
        share = ((theta_next - self.low) / width).clamp(EDGE, 1.0 - EDGE)
        return torch.cat([torch.logit(share).float(), z[:, self.cfg.d:]], dim=-1)  # a confidence coordinate, if any, stays at its start


class BayesStepModel(LearnedRuleModel):
    """f_phi as a tempered Bayesian learner over the task's finite theta set, of fitted temperature.

        z_{t+1} = log_softmax(z_t + gain * l_t),   l_t,k = log P(u_t | x_t; theta_k),   theta_t = softmax(z_t)

    with u_t the executed command the step gives back (the task's evidence, in the goal's frame).
    The task's ``bayes`` learner is the member with gain = its eta and the start at its prior;
    the fit finds both. The MLP's weights stay in the model (zero, unused).
    """

    def __init__(self, cfg: ModelConfig, evidence: Evidence):
        super().__init__(cfg)
        if not cfg.simplex or cfg.confidence > 0:
            raise ValueError("the bayes-step form of f_phi needs theta as a belief over a finite set and no confidence head")
        self.evidence = evidence
        self.gain = nn.Parameter(torch.zeros(1))

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        n, m = self.cfg.n, self.cfg.m
        raw = step.double() * self.feature_std.double() + self.feature_mean.double()
        evidence = self.evidence(raw[:, :n], raw[:, n + m:])  # (B, K) log P(u_t | x_t; theta_k)
        return torch.log_softmax(z.double() + self.gain.double() * evidence, dim=-1).float()


def goal_relative_predictor(task: Task) -> Predictor:
    """The task's ``predict`` in the goal's frame (the frame of f_phi's step features): x^' - x_g from x - x_g with x_g = 0."""

    def predict(theta: Tensor, x_rel: Tensor, u_h: Tensor) -> Tensor:
        zeros = torch.zeros_like(x_rel)
        return task.predict(theta, TaskState(x_rel, torch.zeros(x_rel.shape[0], dtype=torch.long), zeros), u_h)

    return predict


def build_model(cfg: ModelConfig, predictor: Predictor | None = None, evidence: Evidence | None = None) -> LearningDynamicsModel:
    """A fresh f_phi of the architecture ``cfg.arch`` names (the gradient forms need the task's ``predictor``, bayes-step its ``evidence``)."""
    if cfg.arch not in ARCHS:
        raise ValueError(f"model_config.arch is '{cfg.arch}', expected one of {', '.join(ARCHS)}")
    if cfg.arch == "bayes-step":
        if evidence is None:
            raise ValueError("model_config.arch is 'bayes-step', which needs the task's Bayesian evidence; none was given")
        return BayesStepModel(cfg, evidence)
    if cfg.arch in GRADIENT_ARCHS:
        if predictor is None:
            raise ValueError(f"model_config.arch is '{cfg.arch}', which needs the task's one-step prediction; none was given")
        return GradientStepModel(cfg, predictor) if cfg.arch == "gradient-step" else GradientRuleModel(cfg, predictor)
    return LearnedRuleModel(cfg) if cfg.arch == "rule" else LearningDynamicsModel(cfg)
