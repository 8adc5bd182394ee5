"""``huber``: gradient descent on a robust (Huber) loss of the prediction error, so a surprise's pull is capped.

    r = x^_{t+1}(theta_t) - x_{t+1},     rho(r_i) = r_i^2 if |r_i| <= delta, else 2 delta |r_i| - delta^2
    theta_{t+1} = Pi[ theta_t - eta s ⊙ grad_theta sum_i rho(r_i) ]

Within delta of its prediction the step is prediction-error's; beyond it a state entry's error
pulls with the constant force 2 delta instead of 2 |r_i|. People discount single surprising
outcomes as flukes rather than rebuilding their model on each one (robust or "outlier-aware"
updating; Huber 1964 for the loss); such a learner is slow to be taught by large corrections.
delta defaults to 1.345 sigma, Huber's constant for 95 % efficiency under Gaussian noise of
std sigma, with sigma the noise the human expects in a step (the kalman family's ``noise``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from midle_cli.learners.base import Family, LearnerConfig, positive
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS
from midle_cli.tasks import Task, TaskState


@dataclass(frozen=True)
class HuberConfig(LearnerConfig):
    """The prediction-error learner's constants and the error size where its loss turns linear."""

    name: str = "huber"
    delta: float = 0.1
    """Prediction error (state units) beyond which a surprise's pull stops growing."""

    def check(self, task: Task) -> None:
        positive("delta", self.delta, HuberConfig.delta)


class HuberStep(PredictionErrorStep):
    """One gradient step on the Huber loss of each state entry's prediction error."""

    def objective(self, theta: Tensor, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        assert isinstance(self.config, HuberConfig)
        delta = self.config.delta
        r = self.task.predict(theta, state, u_h) - x_next  # (E, n)
        return torch.where(r.abs() <= delta, r.square(), 2.0 * delta * r.abs() - delta**2).sum()


RECORD = Family(
    name="huber", step=HuberStep, config=HuberConfig, settings=("eta", "step_scale", "delta"), origin=OURS,
    summary="a robust (Huber) loss of the prediction error: surprises beyond delta pull with a capped force",
    sources={"eta": OURS, "step_scale": OURS, "delta": OURS},
)
