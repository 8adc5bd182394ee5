"""``likelihood``: gradient ascent on the log-likelihood of the executed command (the paper's gradient learner).

    theta_{t+1} = Pi[ theta_t + eta s ⊙ grad_theta log P(u_t | x_t; theta_t) ]

P is the task's LQ Boltzmann policy, u_t the executed command (what the human felt the system
do), s the per-entry ``step_scale`` and Pi the projection into the task's bounds. The step is
a gradient of the DARE's solution, so its own derivative in the robot's action would need the
DARE's second derivative: a planner plans through it by sampling (cem), not by gradients.
"""

from __future__ import annotations

from torch import Tensor

from midle_cli.learners.base import Family
from midle_cli.learners.prediction_error import PredictionErrorStep
from midle_cli.sources import OURS, PAPER
from midle_cli.tasks import TaskState


class LikelihoodStep(PredictionErrorStep):
    """One gradient step on log P(u | x; theta) per human."""

    sign = 1.0
    """Ascent: the objective is a log-likelihood."""

    def objective(self, theta: Tensor, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        return self.task.log_likelihood(theta, state, u).sum()


RECORD = Family(
    name="likelihood", step=LikelihoodStep, summary="the paper's rule, theta + eta grad P(u | x; theta)", origin=PAPER,
    sources={"eta": OURS, "epsilon": OURS, "rule": OURS, "step_scale": OURS}, gradient_rule=True, reads_next_state=False,
    differentiable=False,
    not_differentiable="its step is a gradient of the DARE's solution, whose own derivative the DARE's adjoint does not give",
)
