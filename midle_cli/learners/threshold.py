"""``threshold``: a gradient rule's step, taken only when it is large enough to notice (the paper's threshold learner).

    g_t = the step of ``rule`` (prediction-error or likelihood) at theta_t
    theta_{t+1} = Pi[ theta_t + g_t ]   if ||g_t|| > epsilon,   theta_t otherwise
"""

from __future__ import annotations

import torch
from torch import Tensor

from midle_cli.learners.base import Family, LearnerConfig, LearnerState, Step, family_of
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS, PAPER
from midle_cli.tasks import Task, TaskState


class ThresholdStep(Step):
    """The rule's step, zeroed where its norm is at most epsilon."""

    def __init__(self, task: Task, config: LearnerConfig):
        super().__init__(task, config)
        rule = family_of(config.rule).step(task, config)
        assert isinstance(rule, PredictionErrorStep)  # config.validate admits gradient rules alone
        self.rule = rule

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        step = self.rule.gradient_step(ls.theta, state, u_h, u, x_next)
        step = torch.where(step.norm(dim=-1, keepdim=True) > self.config.epsilon, step, torch.zeros_like(step))
        return LearnerState(self.project(ls.theta + step), None)


RECORD = Family(
    name="threshold", step=ThresholdStep, summary="the paper's threshold variant of a gradient rule", origin=PAPER,
    sources={"eta": OURS, "epsilon": OURS, "rule": OURS, "step_scale": OURS}, wraps_rule=True, h3_fails_on=("robot-arm",),
)
