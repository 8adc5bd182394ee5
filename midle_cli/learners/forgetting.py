"""``forgetting``: the prediction-error step plus a pull back towards the human's prior.

    theta_{t+1} = Pi[ theta_t - eta s ⊙ grad_theta ||x^_{t+1}(theta_t) - x_{t+1}||^2 + lambda (theta_0 - theta_t) ]

What a person learnt decays unless the evidence keeps renewing it (the forgetting curve of
Ebbinghaus; the decay towards a prior of a leaky integrator, as in volatile-environment models
of learning): without informative steps theta relaxes to theta_0 with the time constant
1 / lambda steps, so a learner taught once drifts back and needs the teaching kept up. The
family state is the episode's theta_0 (E, d).
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from midle_cli.errors import require
from midle_cli.learners.base import Family, LearnerConfig, LearnerState, positive
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS
from midle_cli.tasks import Task, TaskState


@dataclass(frozen=True)
class ForgettingConfig(LearnerConfig):
    """The prediction-error learner's constants and its rate of forgetting."""

    name: str = "forgetting"
    forget: float = 0.05
    """lambda: the fraction of the way back to theta_0 each step goes (in [0, 1))."""

    def check(self, task: Task) -> None:
        positive("forget", self.forget, ForgettingConfig.forget, strict=False)
        require(self.forget < 1, "learner.forget", "< 1 (1 forgets everything every step)", self.forget,
                f"--set learner.forget={ForgettingConfig.forget} (the default)")


class ForgettingStep(PredictionErrorStep):
    """The prediction-error step and lambda (theta_0 - theta)."""

    def init(self, theta0: Tensor) -> LearnerState:
        return LearnerState(theta0, theta0.clone())  # (E, d) the prior it forgets towards

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        step = self.gradient_step(ls.theta, state, u_h, u, x_next)
        return LearnerState(self.project(ls.theta + step + self._pull(ls)), ls.aux)

    def resting(self, ls: LearnerState) -> Tensor:
        return self.project(ls.theta + self._pull(ls))

    def _pull(self, ls: LearnerState) -> Tensor:
        assert ls.aux is not None and isinstance(self.config, ForgettingConfig)
        return self.config.forget * (ls.aux - ls.theta)


RECORD = Family(
    name="forgetting", step=ForgettingStep, config=ForgettingConfig, settings=("eta", "step_scale", "forget"), origin=OURS,
    summary="prediction error with forgetting towards the prior, + lambda (theta_0 - theta)",
    sources={"eta": OURS, "step_scale": OURS, "forget": OURS},
)
