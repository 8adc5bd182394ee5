"""The learner zoo: one record per family, and the batch of simulated humans built from a config.

A new family is one module with a ``Step`` and a ``RECORD``, listed in ``FAMILIES`` below, and
an entry in each task's ``learners`` / ``learner_defaults`` that it applies to.
"""

from __future__ import annotations

from torch import Tensor

from midle_cli.errors import UsageError
from midle_cli.learners import attention, bayes, decaying, forgetting, huber, kalman, likelihood, prediction_error, sign, threshold
from midle_cli.learners.base import FAMILIES, Family, LearnerConfig, _gradient_rules, family_of
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.tasks import Task, TaskState

FAMILIES.update({m.RECORD.name: m.RECORD for m in (
    likelihood, prediction_error, threshold, bayes, decaying, forgetting, huber, sign, kalman, attention)})
LEARNERS = tuple(FAMILIES)
GRADIENT_RULES = _gradient_rules()
"""The rules threshold can gate (valid learner.rule values), the default first."""
family = family_of


def ruling(config: LearnerConfig) -> Family:
    """The family whose step a config runs: learner.rule's for a family that wraps a rule (threshold), else its own."""
    own = family(config.name)
    return family(config.rule) if own.wraps_rule else own


def describe(config: LearnerConfig) -> str:
    """Where a config's rule comes from, in a phrase (the label of a setting in the paper's claims)."""
    own = family(config.name)
    if own.wraps_rule:
        return f"the paper's threshold variant of the {config.rule} rule ({family(config.rule).summary})"
    return own.summary


def paper_expects_h3_to_fail(task: str | None, learner: str | None) -> bool:
    """Whether the paper expects H3 (the robot stops intervening) to fail for this learner on this task."""
    return learner in FAMILIES and task in FAMILIES[learner].h3_fails_on


def learner_config(task: Task, name: str | None, overrides: dict[str, object] | None = None) -> LearnerConfig:
    """The task's default constants for a learner (its default learner when ``name`` is None)."""
    chosen = name or task.default_learner
    record = family(chosen)
    values: dict[str, object] = {"name": chosen, **task.learner_defaults.get(chosen, {})}
    values.update(overrides or {})
    return record.config(**values)  # type: ignore[arg-type]


class Learner:
    """A batch of simulated humans of one learner family on one task (the family's Step behind one interface)."""

    def __init__(self, task: Task, config: LearnerConfig):
        config.validate(task)
        self.task, self.config = task, config
        self.family = family(config.name)
        self.step = step = self.family.step(task, config)
        # how the humans act and learn is the family's Step itself (its methods are documented on learners.base.Step)
        self.init, self.act, self.update, self.mixture = step.init, step.act, step.update, step.mixture
        self.repeat, self.with_theta, self.resting = step.repeat, step.with_theta, step.resting

    @property
    def differentiable(self) -> bool:
        """The step is differentiable in the robot's action without the DARE's second derivative (a planner's adam)."""
        return ruling(self.config).differentiable

    @property
    def not_differentiable(self) -> str:
        """Why a planner cannot differentiate through the step ('' where it can)."""
        return ruling(self.config).not_differentiable

    @property
    def reads_next_state(self) -> bool:
        """The step reads x' (else it reads the commands alone)."""
        return ruling(self.config).reads_next_state

    def gradient_step(self, rule: str, theta: Tensor, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """The unprojected, ungated step eta * s ⊙ grad of a gradient rule's objective under this config's constants: (E, d)."""
        step = family(rule).step(self.task, self.config)
        if not isinstance(step, PredictionErrorStep) or not family(rule).gradient_rule:
            raise UsageError(f"learner rule '{rule}' is not a gradient rule; valid rules: {', '.join(GRADIENT_RULES)}")
        return step.gradient_step(theta, state, u_h, u, x_next)
