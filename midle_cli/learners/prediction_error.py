"""``prediction-error``: gradient descent on the human's one-step prediction error (the authors' later code).

    theta_{t+1} = Pi[ theta_t - eta s ⊙ grad_theta ||x^_{t+1}(theta_t) - x_{t+1}||^2 ]

x^_{t+1}(theta) = the human's own prediction of the next state for their command uH_t
(``task.predict``), x_{t+1} the state the executed command u_t produced, s the per-entry
``step_scale`` (1 where empty) and Pi the projection into the task's bounds.
"""

from __future__ import annotations

from torch import Tensor

from midle_cli.learners.base import Family, LearnerState, Step, partial_theta
from midle_cli.sources import LATER, OURS
from midle_cli.tasks import TaskState


class PredictionErrorStep(Step):
    """One gradient step on ||x^(theta) - x'||^2 per human."""

    sign = -1.0
    """Descent: the objective is an error."""

    def objective(self, theta: Tensor, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """The summed squared prediction error of the batch, a scalar differentiable in theta (E, d)."""
        return (self.task.predict(theta, state, u_h) - x_next).square().sum()

    def gradient_step(self, theta: Tensor, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """The unprojected, ungated step sign * eta * s ⊙ grad of the objective: (E, d)."""
        grad = partial_theta(theta, (state.x, u_h, u, x_next), lambda th: self.objective(th, state, u_h, u, x_next))
        if self.config.step_scale:
            grad = grad * self.scale(grad.dtype)  # (d,) per-entry preconditioner
        return self.sign * self.config.eta * grad

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        return LearnerState(self.project(ls.theta + self.gradient_step(ls.theta, state, u_h, u, x_next)), None)


RECORD = Family(
    name="prediction-error", step=PredictionErrorStep, summary="the authors' later code", origin=LATER,
    sources={"eta": OURS, "epsilon": OURS, "rule": OURS, "step_scale": OURS}, gradient_rule=True,
)
