"""What every simulated learner family shares: its settings, its state, its step's interface and its record.

A family is one module of this package: a ``Step`` (how a batch of humans acts and turns one
observed step (x_t, uH_t, u_t, x_{t+1}) into theta_{t+1}), the settings it reads, and a
``Family`` record that tells the rest of the code what it needs to know about the family
(whether a planner can differentiate through it, whether it holds a finite theta set, where
its rule comes from) without comparing its name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError, require
from midle_cli.tasks import Task, TaskState

LEGACY_KEYS = ("eta", "epsilon", "rule")
"""Keys the four original learners always record (with step_scale when set), so their ids never change."""


@dataclass(frozen=True)
class LearnerConfig:
    """Which learning rule a simulated human follows, and its constants (a family may add constants in a subclass)."""

    name: str = "prediction-error"
    """The learner family (`midle_cli.learners.LEARNERS`)."""
    eta: float = 1.0
    """Step size (gradient rules), likelihood exponent (bayes) or gain multiplier (kalman); see each family."""
    epsilon: float = 0.0
    """threshold: the smallest step norm that changes theta."""
    rule: str = "prediction-error"
    """threshold: the gradient rule it thresholds."""
    step_scale: tuple[float, ...] = ()
    """Gradient rules: per-theta-entry multipliers of eta (a diagonal preconditioner); empty: 1 for every entry."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "step_scale", tuple(float(v) for v in self.step_scale))  # JSON gives a list

    @classmethod
    def from_json(cls, block: Mapping[str, Any]) -> LearnerConfig:
        """The config a stored JSON form describes, of its family's config class."""
        return family_of(str(block.get("name", cls.name))).config(**block)

    def to_json(self) -> dict[str, object]:
        """The plain form stored in manifests and ids: name and the family's settings; an empty step_scale is left out."""
        keys = family_of(self.name).settings
        out: dict[str, object] = {"name": self.name}
        for key in (f.name for f in dataclasses.fields(self)):
            if key in keys and not (key == "step_scale" and not self.step_scale):
                out[key] = list(self.step_scale) if key == "step_scale" else getattr(self, key)
        return out

    def every_key(self) -> dict[str, object]:
        """Every setting the family reads, empty ones included (`midle config show`)."""
        keys = family_of(self.name).settings
        return {k: v for k, v in dataclasses.asdict(self).items() if k == "name" or k in keys}

    def validate(self, task: Task) -> None:
        """Raise a UsageError when the learner does not fit the task or a constant is invalid."""
        record = family_of(self.name)
        if self.name not in task.learners:
            raise UsageError(f"learner '{self.name}' does not apply to task {task.name}; valid learners: {', '.join(task.learners)}")
        unused = [f.name for f in dataclasses.fields(LearnerConfig)
                  if f.name not in ("name", *record.settings) and getattr(self, f.name) != f.default]
        if unused:
            raise UsageError(f"learner.{unused[0]} does not apply to learner '{self.name}' (its settings: "
                             f"{', '.join('learner.' + k for k in record.settings)}); fix: drop learner.{unused[0]}")
        require(self.eta > 0, "learner.eta", "> 0", self.eta)
        require(not self.epsilon < 0, "learner.epsilon", ">= 0", self.epsilon)
        rules = _gradient_rules()
        if self.rule not in rules:  # checked for every learner: a junk value would still name the demos
            raise UsageError(f"learner.rule must be one of {', '.join(rules)}, got '{self.rule}' "
                             "(only the threshold learner uses it); fix: --set learner.rule=prediction-error")
        d = task.layout.dim
        if self.step_scale and (len(self.step_scale) != d or not all(v > 0 for v in self.step_scale)):
            raise UsageError(f"learner.step_scale needs {d} values > 0 (one per theta entry: {', '.join(task.layout.names)}) "
                             f"or none, got {list(self.step_scale)}; fix: e.g. --set learner.step_scale=[{','.join(['1.0'] * d)}]")
        self.check(task)

    def check(self, task: Task) -> None:
        """A family's own checks of its constants (none for the shared ones)."""


FAMILIES: dict[str, Family] = {}
"""Every family's record by name, filled by ``midle_cli.learners.registry`` (imported with the package, before any config is used)."""


def family_of(name: str) -> Family:
    """The record of the family ``name``; a usage error lists the valid names."""
    try:
        return FAMILIES[name]
    except KeyError:
        raise UsageError(f"unknown learner '{name}'; valid learners: {', '.join(FAMILIES)}") from None


def _gradient_rules() -> tuple[str, ...]:
    """The rules threshold can gate (valid learner.rule values), the default first."""
    return tuple(sorted((f.name for f in FAMILIES.values() if f.gradient_rule), key=lambda name: name != LearnerConfig.rule))


def positive(key: str, value: float, default: float, strict: bool = True) -> None:
    """A UsageError unless a family's constant is > 0 (or >= 0), naming the setting and its default."""
    require(value > 0 if strict else value >= 0, f"learner.{key}", f"{'>' if strict else '>='} 0", value,
            f"--set learner.{key}={default} (the default)")


class LearnerState(NamedTuple):
    """A batch of learners' internal models and what else each family carries from step to step."""

    theta: Tensor  # (E, d)
    aux: Tensor | None = None  # (E, ...) the family's own state: bayes' log-posterior (E, K), a step count (E, 1), a covariance (E, d, d)


class Step:
    """A batch of simulated humans of one family on one task: how they act and learn.

    Subclasses override ``update`` (and where their state holds more than theta, ``init``,
    ``with_theta`` or ``mixture``). Every returned theta lies in the task's bounds.
    """

    def __init__(self, task: Task, config: LearnerConfig):
        self.task, self.config = task, config

    def init(self, theta0: Tensor) -> LearnerState:
        """Learner state for initial thetas (E, d)."""
        return LearnerState(theta0, None)

    def mixture(self, ls: LearnerState) -> tuple[Tensor, Tensor] | None:
        """The thetas (K, d) the humans act on and their log-weights (E, K), for a posterior over a set; None: each acts on ls.theta."""
        return None

    def act(self, ls: LearnerState, state: TaskState, draws: Draws | torch.Generator) -> Tensor:
        """The humans' commands uH (E, m), drawn under their current internal models."""
        mix = self.mixture(ls)
        if mix is None:
            return self.task.sample_action(ls.theta, state, draws)
        thetas, log_weights = mix
        draws = Draws.of(draws)
        pick = draws.categorical(log_weights.exp())  # (E,) the theta each human acts on
        return self.task.sample_action(thetas[pick], state, draws)

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        """The state after one observed step: commands uH, executed u (E, m), next state (E, n)."""
        raise NotImplementedError

    def repeat(self, ls: LearnerState, k: int) -> LearnerState:
        """Each episode's state repeated k times (episode-major), for a planner's sampled candidates."""
        return LearnerState(ls.theta.repeat_interleave(k, 0), None if ls.aux is None else ls.aux.repeat_interleave(k, 0))

    def with_theta(self, ls: LearnerState, theta: Tensor) -> LearnerState:
        """The state with theta (E, d) set from the truth (an oracle reading the human); the family's own state stays."""
        return LearnerState(theta, ls.aux)

    def resting(self, ls: LearnerState) -> Tensor:
        """theta (E, d) after a step that held no information (x' exactly as the human predicted): the family's claim."""
        return ls.theta

    def project(self, theta: Tensor) -> Tensor:
        """theta (E, d) mapped into the task's bounds."""
        return self.task.layout.project(theta)

    def scale(self, dtype: torch.dtype) -> Tensor | float:
        """The per-entry multipliers of eta (d,), or 1.0 where learner.step_scale is empty."""
        return torch.tensor(self.config.step_scale, dtype=dtype) if self.config.step_scale else 1.0


def partial_theta(theta: Tensor, inputs: tuple[Tensor, ...], objective: Callable[[Tensor], Tensor]) -> Tensor:
    """d objective / d theta (E, d) at theta, holding the other inputs fixed.

    Where grad mode is on and an input carries a graph (a planner differentiating through the
    learner), the derivative keeps its graph, so a step built from it is differentiable in theta,
    the commands and x_next.
    """
    keep = torch.is_grad_enabled() and any(v.requires_grad for v in (theta, *inputs))
    with torch.enable_grad():
        # the partial derivative in theta alone: a fresh offset, so paths through uH or x_next do not count
        wrt = torch.zeros_like(theta, requires_grad=True)
        th = (theta if keep else theta.detach()) + wrt
        (grad,) = torch.autograd.grad(objective(th), wrt, create_graph=keep)
    return grad


def prediction_jacobian(task: Task, theta: Tensor, state: TaskState, u_h: Tensor) -> tuple[Tensor, Tensor]:
    """The human's prediction x^(theta) (E, n) and its Jacobian H = d x^ / d theta (E, n, d), one backward pass per state entry."""
    keep = torch.is_grad_enabled() and any(v.requires_grad for v in (theta, state.x, u_h))
    with torch.enable_grad():
        wrt = torch.zeros_like(theta, requires_grad=True)
        x_hat = task.predict((theta if keep else theta.detach()) + wrt, state, u_h)  # (E, n)
        rows = [torch.autograd.grad(x_hat[:, i].sum(), wrt, create_graph=keep, retain_graph=True, allow_unused=True)[0]
                for i in range(x_hat.shape[1])]
    H = torch.stack([torch.zeros_like(theta) if r is None else r for r in rows], dim=1)  # (E, n, d)
    return (x_hat if keep else x_hat.detach()), H



@dataclass(frozen=True)
class Family:
    """One learner family's record: what the rest of the code may know about it, so none compares its name."""

    name: str
    """The family's name (``learner.name``)."""
    step: type[Step]
    """Its implementation, built per task and config."""
    summary: str
    """Where the rule comes from, in a phrase (the paper's claims table labels a setting with it)."""
    origin: str
    """The rule's source in one word of midle_cli.sources: paper, authors' later code, our choice."""
    sources: Mapping[str, str]
    """The source of each setting's per-task default, one word of midle_cli.sources each."""
    config: type[LearnerConfig] = LearnerConfig
    """Its config class: LearnerConfig, or a subclass adding the family's constants."""
    settings: tuple[str, ...] = (*LEGACY_KEYS, "step_scale")
    """The learner.* keys it reads, recorded in its JSON form (the others must keep their defaults)."""
    differentiable: bool = True
    """Its step is differentiable in the robot's action without the DARE's second derivative (the planner's adam needs it)."""
    not_differentiable: str = ""
    """Why not, where not (the planner's usage error says it)."""
    theta_set: bool = False
    """It holds a posterior over the task's finite theta set (task.theta_set())."""
    reads_next_state: bool = True
    """Its step reads x' (a step with x' exactly as the human predicted then holds no information for it)."""
    gradient_rule: bool = False
    """A gradient rule the threshold family can gate (a valid learner.rule)."""
    wraps_rule: bool = False
    """It runs learner.rule's step: differentiability comes from that rule's family."""
    h3_fails_on: tuple[str, ...] = ()
    """Tasks on which the paper expects H3 (the robot stops intervening) to fail for this learner."""
