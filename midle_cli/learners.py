"""Simulated human learners, batched over episodes.

Each learner turns one observed step (x_t, uH_t, u_t, x_{t+1}) into theta_{t+1}:

- ``likelihood`` (the paper's gradient learner): theta += eta * grad_theta log P(u_t | x_t; theta),
  with u_t the executed command.
- ``prediction-error`` (the authors' later code): theta -= eta * grad_theta ||x^_{t+1}(theta) - x_{t+1}||^2,
  where x^ is the human's own prediction for their command uH_t.

Either gradient rule may scale its step per theta entry (``step_scale``, a diagonal
preconditioner s: theta += eta * s ⊙ grad), so that entries in different units learn at
comparable rates; empty (the default) is the plain rule with one eta for every entry.
- ``threshold``: either rule (``rule``), applied only when the step's norm exceeds ``epsilon``.
- ``bayes``: a belief b over a finite theta set, b'(theta) ∝ P(u_t | x_t; theta)^eta b(theta)
  (eta = 1 is exact Bayes; eta < 1 a conservative updater); theta is the posterior mean and
  the human acts under the belief.

Every theta is projected back into the task's bounds after a step.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.tasks import Task, TaskState

LEARNERS = ("likelihood", "prediction-error", "threshold", "bayes")
GRADIENT_RULES = ("prediction-error", "likelihood")


@dataclass(frozen=True)
class LearnerConfig:
    """Which learning rule a simulated human follows, and its constants."""

    name: str = "prediction-error"
    """One of likelihood, prediction-error, threshold, bayes."""
    eta: float = 1.0
    """Step size (gradient rules) or likelihood exponent (bayes)."""
    epsilon: float = 0.0
    """threshold: the smallest step norm that changes theta."""
    rule: str = "prediction-error"
    """threshold: the gradient rule it thresholds."""
    step_scale: tuple[float, ...] = ()
    """Gradient rules: per-theta-entry multipliers of eta (a diagonal preconditioner); empty: 1 for every entry."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "step_scale", tuple(float(v) for v in self.step_scale))  # JSON gives a list

    def to_json(self) -> dict[str, object]:
        """The plain form stored in manifests and ids; an empty step_scale is left out, so plain rules keep their ids."""
        out: dict[str, object] = dataclasses.asdict(self)
        if not self.step_scale:
            del out["step_scale"]
        else:
            out["step_scale"] = list(self.step_scale)
        return out

    def validate(self, task: Task) -> None:
        """Raise a UsageError when the learner does not fit the task or a constant is invalid."""
        if self.name not in task.learners:
            raise UsageError(
                f"learner '{self.name}' does not apply to task {task.name}; "
                f"valid learners: {', '.join(task.learners)}"
            )
        if not self.eta > 0:
            raise UsageError(f"learner.eta must be > 0, got {self.eta}")
        if self.epsilon < 0:
            raise UsageError(f"learner.epsilon must be >= 0, got {self.epsilon}")
        if self.rule not in GRADIENT_RULES:  # checked for every learner: a junk value would still name the demos
            raise UsageError(f"learner.rule must be one of {', '.join(GRADIENT_RULES)}, got '{self.rule}' "
                             "(only the threshold learner uses it); fix: --set learner.rule=prediction-error")
        d = task.layout.dim
        if self.step_scale and (len(self.step_scale) != d or not all(v > 0 for v in self.step_scale)):
            raise UsageError(f"learner.step_scale needs {d} values > 0 (one per theta entry: {', '.join(task.layout.names)}) "
                             f"or none, got {list(self.step_scale)}; fix: e.g. --set learner.step_scale=[{','.join(['1.0'] * d)}]")


class LearnerState(NamedTuple):
    """A batch of learners' internal models."""

    theta: Tensor  # (E, d)
    log_belief: Tensor | None  # (E, K) for bayes, else None


class Learner:
    """A batch of simulated humans of one learner family on one task."""

    def __init__(self, task: Task, config: LearnerConfig):
        config.validate(task)
        self.task = task
        self.config = config
        self.theta_set = task.theta_set() if config.name == "bayes" else None  # (K, d)

    def init(self, theta0: Tensor) -> LearnerState:
        """Learner state for initial thetas (E, d)."""
        if self.theta_set is None:
            return LearnerState(theta0, None)
        log_belief = self.task.prior_log_belief(theta0)
        return LearnerState(log_belief.exp() @ self.theta_set, log_belief)

    def act(self, ls: LearnerState, state: TaskState, draws: Draws | torch.Generator) -> Tensor:
        """The humans' commands uH (E, m), drawn under their current internal models."""
        if ls.log_belief is None or self.theta_set is None:
            return self.task.sample_action(ls.theta, state, draws)
        draws = Draws.of(draws)
        pick = draws.categorical(ls.log_belief.exp())  # (E,) the theta each human acts on
        return self.task.sample_action(self.theta_set[pick], state, draws)

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        """theta_{t+1} from one observed step: commands uH, executed u (E, m), next state (E, n)."""
        if ls.log_belief is not None and self.theta_set is not None:
            return self._bayes(ls.log_belief, state, u)
        rule = self.config.rule if self.config.name == "threshold" else self.config.name
        step = self.gradient_step(rule, ls.theta, state, u_h, u, x_next)
        if self.config.name == "threshold":
            step = torch.where(step.norm(dim=-1, keepdim=True) > self.config.epsilon, step, torch.zeros_like(step))
        return LearnerState(self.task.layout.project(ls.theta + step), None)

    def gradient_step(
        self, rule: str, theta: Tensor, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor
    ) -> Tensor:
        """The unthresholded step eta * grad of the rule's objective: (E, d).

        Where grad mode is on and an input carries a graph (a planner differentiating through the
        learner), the step keeps its graph, so it is differentiable in theta, the commands and x_next.
        """
        inputs = (theta, state.x, u_h, u, x_next)
        keep = torch.is_grad_enabled() and any(v.requires_grad for v in inputs)
        with torch.enable_grad():
            # the partial derivative in theta alone: a fresh offset, so paths through uH or x_next do not count
            wrt = torch.zeros_like(theta, requires_grad=True)
            th = (theta if keep else theta.detach()) + wrt
            if rule == "likelihood":
                objective = self.task.log_likelihood(th, state, u).sum()
                sign = 1.0
            else:
                objective = (self.task.predict(th, state, u_h) - x_next).square().sum()
                sign = -1.0
            (grad,) = torch.autograd.grad(objective, wrt, create_graph=keep)
        if self.config.step_scale:
            grad = grad * torch.tensor(self.config.step_scale, dtype=grad.dtype)  # (d,) per-entry preconditioner
        return sign * self.config.eta * grad

    def _bayes(self, log_belief: Tensor, state: TaskState, u: Tensor) -> LearnerState:
        assert self.theta_set is not None
        loglik = self.task.theta_set_log_likelihood(state, u)  # (E, K)
        log_belief = torch.log_softmax(log_belief + self.config.eta * loglik, dim=-1)
        return LearnerState(log_belief.exp() @ self.theta_set, log_belief)


def learner_config(task: Task, name: str | None, overrides: dict[str, object] | None = None) -> LearnerConfig:
    """The task's default constants for a learner (its default learner when ``name`` is None)."""
    chosen = name or task.default_learner
    if chosen not in LEARNERS:
        raise UsageError(f"unknown learner '{chosen}'; valid learners: {', '.join(LEARNERS)}")
    values: dict[str, object] = {"name": chosen, **task.learner_defaults.get(chosen, {})}
    values.update(overrides or {})
    return LearnerConfig(**values)  # type: ignore[arg-type]
