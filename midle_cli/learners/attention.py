"""``attention``: the prediction-error step on one theta entry at a time, the one whose step is largest.

    g = -eta s ⊙ grad_theta ||x^_{t+1}(theta_t) - x_{t+1}||^2,     i* = argmax_i |g_i|
    theta_{t+1} = Pi[ theta_t + g_{i*} e_{i*} ]

Limited attention: a person revises one entry of theta at a time, the one the surprise points at most
clearly, and leaves the rest (selective attention in learning, Kruschke 2001; one dimension
at a time in category learning). With one theta entry (the lander's B_omega) it is the
prediction-error learner itself.
"""

from __future__ import annotations

import torch
from torch import Tensor

from midle_cli.learners.base import Family, LearnerState
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS
from midle_cli.tasks import TaskState


class AttentionStep(PredictionErrorStep):
    """The prediction-error step, kept on its largest entry alone."""

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        step = self.gradient_step(ls.theta, state, u_h, u, x_next)  # (E, d)
        focus = torch.zeros_like(step).scatter_(1, step.abs().argmax(dim=1, keepdim=True), 1.0)  # (E, d) one-hot
        return LearnerState(self.project(ls.theta + focus * step), None)


RECORD = Family(
    name="attention", step=AttentionStep, settings=("eta", "step_scale"), origin=OURS,
    summary="prediction error on one theta entry at a time, the one of largest step",
    sources={"eta": OURS, "step_scale": OURS},
)
