"""Lunar Lander: keep the lander upright; the human learns the control matrix B.

State x = (psi, omega): tilt (rad) and tilt rate (rad per step); command u: engine force.
True dynamics x' = A* x + B* u with A* = [[1, 0.2], [0, 1]], B* = [0, 0.5] (paper, 6.1).
theta = B as the human believes it (2 outputs, paper appendix C); the human is rewarded for
x = 0 with Q = I, R = 5 (the authors' later code). Episode of 20 steps of 0.2 s, start
psi ~ U(0.3, 0.5), omega = 0, theta_0 = (0, 1.0): the human believes the engine is twice as
strong as it is (authors' later code). Demos draw x_0 ~ U([-2, 2]^2) (authors' later code)
and theta_0 ~ U([-0.2, 0.2] x [0.2, 1.2]) (our choice, covering the evaluation theta_0).
beta, the learners' step sizes and the robot's bounds are our choices, made so that an
unassisted learner improves visibly but slowly within one episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.lq import LQModel
from midle_cli.tasks.base import HumanModel, Task, TaskState, ThetaLayout, Vector, diag, quad, uniform


@dataclass(frozen=True)
class LunarLander(Task):
    """The paper's Lunar Lander teaching task (theta = B)."""

    name: ClassVar[str] = "lunar-lander"
    learners: ClassVar[tuple[str, ...]] = ("prediction-error", "likelihood", "threshold")
    default_learner: ClassVar[str] = "prediction-error"
    learner_defaults: ClassVar[dict[str, dict[str, float | str]]] = {
        "prediction-error": {"eta": 2.0},
        "likelihood": {"eta": 0.002},
        "threshold": {"eta": 2.0, "epsilon": 0.002, "rule": "prediction-error"},
    }
    n: ClassVar[int] = 2
    m: ClassVar[int] = 1

    steps: int = 20
    dt: float = 0.2
    beta: float = 50.0
    assist_scale: float = 0.5
    action_bound: float = 1.0
    A: tuple[Vector, ...] = ((1.0, 0.2), (0.0, 1.0))
    """True (and believed) state matrix A* (paper)."""
    theta_star: Vector = (0.0, 0.5)  # type: ignore[assignment]
    """True control matrix B* = (B_psi, B_omega) (paper)."""
    theta_0: Vector = (0.0, 1.0)  # type: ignore[assignment]
    """The human's initial belief about B in evaluation episodes (authors' later code)."""
    Q: Vector = (1.0, 1.0)
    """Diagonal of the human's state cost (authors' later code)."""
    R: float = 5.0
    """The human's command cost (authors' later code)."""
    x0_low: Vector = (0.3, 0.0)
    """Lower corner of the evaluation start state."""
    x0_high: Vector = (0.5, 0.0)
    """Upper corner of the evaluation start state."""
    demo_x0_low: Vector = (-2.0, -2.0)
    """Lower corner of the demo start state (authors' later code)."""
    demo_x0_high: Vector = (2.0, 2.0)
    """Upper corner of the demo start state (authors' later code)."""
    demo_theta0_low: Vector = (-0.2, 0.2)
    """Lower corner of the demo theta_0 (our choice)."""
    demo_theta0_high: Vector = (0.2, 1.2)
    """Upper corner of the demo theta_0 (our choice)."""
    theta_low: Vector = (-0.5, 0.05)
    """Lower bound of theta; B_omega > 0 keeps the human's model stabilisable."""
    theta_high: Vector = (0.5, 1.5)
    """Upper bound of theta."""

    @property
    def layout(self) -> ThetaLayout:
        return ThetaLayout(("B_psi", "B_omega"), self.theta_low, self.theta_high)

    def initial(self, episodes: int, generator: torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        if demo:
            x = uniform(self.demo_x0_low, self.demo_x0_high, episodes, generator)
            theta = uniform(self.demo_theta0_low, self.demo_theta0_high, episodes, generator)
        else:
            x = uniform(self.x0_low, self.x0_high, episodes, generator)
            theta = self.tensor(self.theta_0).expand(episodes, -1).clone()
        return TaskState(x, torch.zeros(episodes, dtype=torch.int64), torch.zeros_like(x)), theta

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return state.x @ self.tensor(self.A).T + u * self.tensor(self.theta_star)

    def _model(self, B: Tensor, batch: tuple[int, ...]) -> LQModel:
        zeros_x = torch.zeros(*batch, self.n, dtype=B.dtype)
        return LQModel(
            A=self.tensor(self.A),
            B=B.unsqueeze(-1),  # (..., 2, 1)
            Q=diag(self.tensor(self.Q)),
            R=self.tensor(((self.R,),)),
            x_goal=zeros_x,
            u_offset=torch.zeros(*batch, self.m, dtype=B.dtype),
        )

    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        E = theta.shape[0]
        model = self._model(theta[:, None, :], (E, 1))
        return HumanModel(model, torch.zeros(E, 1, dtype=theta.dtype))

    def predict(self, theta: Tensor, state: TaskState, u: Tensor) -> Tensor:
        return state.x @ self.tensor(self.A).T + u * theta

    def true_model(self, state: TaskState) -> LQModel:
        return self._model(self.tensor(self.theta_star), (state.x.shape[0],))

    def robot_reward(self, theta: Tensor, state: TaskState, u: Tensor, u_h: Tensor) -> Tensor:
        return -(theta - self.tensor(self.theta_star)).square().sum(-1) - (u - u_h).square().sum(-1)

    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        return quad(diag(self.tensor(self.Q)), state.x) + self.R * u.square().sum(-1)
