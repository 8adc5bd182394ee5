"""``sign``: a step of fixed size in the direction that reduces the prediction error (sign-based updating).

    theta_{t+1} = Pi[ theta_t - eta s ⊙ sign(grad_theta ||x^_{t+1}(theta_t) - x_{t+1}||^2) ]

Each entry moves by its fixed increment eta s_i, up or down, whatever the size of the
surprise (no step where the gradient is exactly zero). People often judge only the direction
of an error ("the lander turned more than I expected, so the engine is stronger") and adjust
by a habitual amount: a qualitative, sign-based update (sign-SGD; the fixed-step staircase of
psychophysics). Its step is piecewise constant in the robot's action (its derivative is zero
almost everywhere), so a planner plans through it by sampling (cem). eta is in theta's units.
"""

from __future__ import annotations

from torch import Tensor

from midle_cli.learners.base import Family, LearnerState
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS
from midle_cli.tasks import TaskState


class SignStep(PredictionErrorStep):
    """eta s ⊙ the sign of the prediction-error descent direction."""

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        direction = self.gradient_step(ls.theta, state, u_h, u, x_next).sign()  # eta s > 0: the sign is the descent's
        return LearnerState(self.project(ls.theta + self.config.eta * self.scale(direction.dtype) * direction), None)


RECORD = Family(
    name="sign", step=SignStep, settings=("eta", "step_scale"), origin=OURS,
    summary="a fixed-size step along the sign of the prediction error's gradient",
    sources={"eta": OURS, "step_scale": OURS}, differentiable=False,
    not_differentiable="its step is piecewise constant in the robot's action (a derivative of zero almost everywhere)",
)
