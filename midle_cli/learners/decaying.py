"""``decaying``: the prediction-error step, slowing with experience (a hyperbolic learning-rate schedule).

    eta_t = eta / (1 + t / tau)
    theta_{t+1} = Pi[ theta_t - eta_t s ⊙ grad_theta ||x^_{t+1}(theta_t) - x_{t+1}||^2 ]

t counts the steps the human has seen this episode (0 at the first). A person adjusts their
model readily while it is new and less as it settles: the power law of practice (Newell and
Rosenbloom 1981) and the 1/t rate of a learner that averages its evidence are the classic
forms. tau is the number of steps after which the rate has halved. The family state is t (E, 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from midle_cli.learners.base import Family, LearnerConfig, LearnerState, positive
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS
from midle_cli.tasks import Task, TaskState


@dataclass(frozen=True)
class DecayingConfig(LearnerConfig):
    """The prediction-error learner's constants and the time scale of its slowing."""

    name: str = "decaying"
    tau: float = 20.0
    """Steps after which the rate has halved (eta_t = eta / (1 + t / tau))."""

    def check(self, task: Task) -> None:
        positive("tau", self.tau, DecayingConfig.tau)


class DecayingStep(PredictionErrorStep):
    """The prediction-error step times 1 / (1 + t / tau)."""

    def init(self, theta0: Tensor) -> LearnerState:
        return LearnerState(theta0, torch.zeros(theta0.shape[0], 1, dtype=theta0.dtype))  # (E, 1) steps seen

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        assert ls.aux is not None and isinstance(self.config, DecayingConfig)
        rate = 1.0 / (1.0 + ls.aux / self.config.tau)  # (E, 1)
        step = rate * self.gradient_step(ls.theta, state, u_h, u, x_next)
        return LearnerState(self.project(ls.theta + step), ls.aux + 1.0)


RECORD = Family(
    name="decaying", step=DecayingStep, config=DecayingConfig, settings=("eta", "step_scale", "tau"), origin=OURS,
    summary="prediction error with a rate that decays with experience, eta / (1 + t / tau)",
    sources={"eta": OURS, "step_scale": OURS, "tau": OURS},
)
