"""Preference Influence: the human reaches for a cup in a straight line; above-then-down grasps better.

State x: end-effector position (m, 3); command u: velocity command (3); bias-free arm
dynamics x' = x + B u, B = 0.4 I (paper, 6.2). theta = diag Q (3 outputs, paper appendix
C): how much the human weighs the error to the cup along each axis. The human starts with
Q = I, which moves in a straight line; the robot knows Q* = diag(1, 1, 0.1), which closes
the horizontal error first and then descends (the weights of the authors' goal-influence
study script). Robot reward -e'Q*e - u'R*u - ||u - uH||^2 with e = x - cup (paper).
Cup, start, R and beta are our choices. The Bayesian learner holds a belief over a 3^3
grid of diag Q values, starting from a Gaussian kernel around theta_0.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.lq import LQModel
from midle_cli.tasks.base import HumanModel, Task, TaskState, ThetaLayout, Vector, diag, quad, uniform


@dataclass(frozen=True)
class PreferenceInfluence(Task):
    """The paper's Preference Influence assistance task (theta = diag Q)."""

    name: ClassVar[str] = "preference-influence"
    learners: ClassVar[tuple[str, ...]] = ("likelihood", "bayes")
    default_learner: ClassVar[str] = "likelihood"
    learner_defaults: ClassVar[dict[str, dict[str, float | str | tuple[float, ...]]]] = {
        "likelihood": {"eta": 0.002},
        "bayes": {"eta": 0.05},
    }
    n: ClassVar[int] = 3
    m: ClassVar[int] = 3
    positive: ClassVar[tuple[str, ...]] = ("R", "B", "theta_low")
    free_length: ClassVar[tuple[str, ...]] = ("bayes_grid",)

    steps: int = 40
    dt: float = 0.2
    beta: float = 20.0
    assist_scale: float = 0.2
    action_bound: float = 0.5
    theta_star: Vector = (1.0, 1.0, 0.1)  # type: ignore[assignment]
    """Q* diagonal the robot knows grasps well (authors' study script weights)."""
    theta_0: Vector = (1.0, 1.0, 1.0)  # type: ignore[assignment]
    """The human's initial diag Q: a straight-line reach (paper)."""
    B: float = 0.4
    """Responsiveness of the bias-free arm, B = b I (paper)."""
    R: float = 1.0
    """Command cost R = R* = r I (our choice)."""
    cup: Vector = (0.6, 0.0, 0.05)
    """Cup position (m) (our choice)."""
    x0: Vector = (0.2, 0.3, 0.35)
    """Evaluation start position (m) (our choice)."""
    start_spread: float = 0.02
    """Half-width of the uniform jitter of the start (m)."""
    demo_spread: float = 0.25
    """Half-width of the demo start box around x0 (m)."""
    theta_low: Vector = (0.05, 0.05, 0.05)
    """Lower bound of diag Q (keeps Q positive)."""
    theta_high: Vector = (2.0, 2.0, 2.0)
    """Upper bound of diag Q."""
    bayes_grid: Vector = (0.1, 0.55, 1.0)
    """Values per axis of the Bayesian learner's diag Q grid."""
    bayes_prior_width: float = 0.3
    """Width of the Gaussian kernel that turns theta_0 into the Bayesian prior."""

    @property
    def layout(self) -> ThetaLayout:
        return ThetaLayout(("Q_xx", "Q_yy", "Q_zz"), self.theta_low, self.theta_high)

    def theta_set(self) -> Tensor:
        return self.tensor(tuple(itertools.product(self.bayes_grid, repeat=3)))

    def prior_log_belief(self, theta: Tensor) -> Tensor:
        sq_dist = (theta[:, None, :] - self.theta_set()[None]).square().sum(-1)  # (E, K)
        return torch.log_softmax(-0.5 * sq_dist / self.bayes_prior_width**2, dim=-1)

    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        s = self.demo_spread if demo else self.start_spread
        x = self.tensor(self.x0) + uniform((-s, -s, -s / 2), (s, s, s / 2), episodes, draws)
        theta = self.initial_theta(episodes, draws, demo)
        goal = self.tensor(self.cup).expand_as(x).clone()
        return TaskState(x, torch.zeros(episodes, dtype=torch.int64), goal), theta

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return state.x + self.B * u

    def _model(self, Q: Tensor, state: TaskState) -> LQModel:
        eye = torch.eye(3, dtype=Q.dtype)
        goal = state.goal
        return LQModel(eye, self.B * eye, Q, self.R * eye, goal, torch.zeros_like(goal))

    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        model = self._model(diag(theta), state)
        model = LQModel(model.A, model.B, model.Q[:, None], model.R, model.x_goal[:, None], model.u_offset[:, None])
        return HumanModel(model, torch.zeros(theta.shape[0], 1, dtype=theta.dtype))

    def true_model(self, state: TaskState) -> LQModel:
        return self._model(diag(self.tensor(self.theta_star)), state)

    def robot_reward(self, theta: Tensor, state: TaskState, u: Tensor, u_h: Tensor) -> Tensor:
        return -self.task_cost(state, u) - (u - u_h).square().sum(-1)

    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        e = state.x - state.goal
        return quad(diag(self.tensor(self.theta_star)), e) + self.R * u.square().sum(-1)
