"""Lunar Lander: keep the lander upright; the human learns how strongly the engine acts.

State x = (psi, omega): tilt (rad) and tilt rate (rad per step); command u: engine force.
True dynamics x' = A* x + B* u with A* = [[1, 0.2], [0, 1]], B* = [0, 0.5] (paper, 6.1).
The human is rewarded for x = 0 with Q = I (the authors' later code) and R = 0.5. Episode of
20 steps of 0.2 s, start psi ~ U(0.3, 0.5), omega = 0, and the human's initial belief
B_0 = (0, 1.0): the engine looks twice as strong as it is (authors' later code). Demos start
from x_0 ~ U([-1, 1]^2) with randomised robot corrections (paper): by default
(simulate.robot = "structured") the robot scales the human's command by k in
[-demo_gain, demo_gain], held or ramped over the episode, plus white noise; theta_0 is
jittered by demo_theta0_spread = 0.5 = |B*_omega - B_0,omega|, so demo starts reach theta*.
Measured at seed 0, 50 demos: the change of B_omega over an episode has std 0.14 under white
noise, 0.30 under structured corrections (one prior).

Identifiability sets R, beta and the demo range. An LQ human reveals B only through the
gain K = (R + B'PB)^{-1} B'PA, which barely moves with B when commands are expensive: with
the authors' R = 5, halving B changes the optimal command by 0.6 action-noise standard
deviations at beta = 50, too little for a fit from 50 demos to track theta. R = 0.5 and
beta = 200 (noise about 1/6 of a typical command) make the commands informative. The
prediction-error step grows with uH^2, so demos start within [-1, 1]^2 (the authors'
[-2, 2]^2 made eta = 2 jump between the theta bounds) and eta = 0.4 keeps steps stable.

theta: by default the believed B_omega alone (`learned = "B_omega"`, as in the authors'
later code); `learned = "B"` makes theta the whole believed B (2 outputs, paper appendix C).
The human's commands identify B only along one direction: every B on a ridge from about
(-0.25, 0.77) to (0.25, 0.05) gives nearly the same gain K, so with both entries free the
fitted theta wanders along the ridge while the likelihood stays high. Learning B_omega with
B_psi = 0 known removes the ridge.

beta, the learners' step sizes and the robot's bounds are our choices, made so that an
unassisted learner improves visibly but slowly within one episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import require
from midle_cli.lq import LQModel
from midle_cli.tasks.base import ZOO, HumanModel, Task, TaskState, ThetaLayout, Vector, diag, quad, uniform

B_NAMES = ("B_psi", "B_omega")
B_LOW = (-0.5, 0.05)  # B_omega > 0 keeps the human's model stabilisable
B_HIGH = (0.5, 1.5)
NOISE = 0.125  # std of a step's state change the human puts down to noise: alpha B*_omega assist_scale = 0.5 * 0.5 * 0.5


@dataclass(frozen=True)
class LunarLander(Task):
    """The paper's Lunar Lander teaching task (theta = the believed B, or its B_omega entry)."""

    name: ClassVar[str] = "lunar-lander"
    learners: ClassVar[tuple[str, ...]] = ("prediction-error", "likelihood", "threshold", *ZOO)
    default_learner: ClassVar[str] = "prediction-error"
    learner_defaults: ClassVar[dict[str, dict[str, float | str | tuple[float, ...]]]] = {
        "prediction-error": {"eta": 0.4},
        "likelihood": {"eta": 0.0002},
        "threshold": {"eta": 0.4, "epsilon": 0.005, "rule": "prediction-error"},
        # the zoo (docs/learners.md): prediction-error's eta wherever a family takes its step
        "decaying": {"eta": 0.4, "tau": 20.0},  # the rate halves over one episode (20 steps)
        "forgetting": {"eta": 0.4, "forget": 0.05},  # forgets with a time constant of one episode, 1 / 20 steps
        "huber": {"eta": 0.4, "delta": 0.168},  # 1.345 sigma, sigma = NOISE (Huber's 95 % efficiency constant)
        "sign": {"eta": 0.025},  # demo_theta0_spread / steps = 0.5 / 20: right signs cover |theta* - theta_0| in an episode
        "kalman": {"eta": 1.0, "noise": NOISE, "prior_std": 0.289},  # prior: std of the demos' U(-0.5, 0.5) jitter of theta_0
        "attention": {"eta": 0.4},  # one theta entry: prediction-error itself
    }
    n: ClassVar[int] = 2
    m: ClassVar[int] = 1
    positive: ClassVar[tuple[str, ...]] = ("R",)
    non_negative: ClassVar[tuple[str, ...]] = ("Q",)

    steps: int = 20
    dt: float = 0.2
    beta: float = 200.0
    assist_scale: float = 0.5
    action_bound: float = 1.0
    demo_theta0_spread: float = 0.5
    learned: str = "B_omega"
    """Which entries of B the human learns: "B_omega" (default) or "B" (both)."""
    A: tuple[Vector, ...] = ((1.0, 0.2), (0.0, 1.0))
    """True (and believed) state matrix A* (paper)."""
    B_star: Vector = (0.0, 0.5)
    """True control matrix B* = (B_psi, B_omega) (paper)."""
    B_0: Vector = (0.0, 1.0)
    """The human's initial internal model of B (authors' later code)."""
    Q: Vector = (1.0, 1.0)
    """Diagonal of the human's state cost (authors' later code)."""
    R: float = 0.5
    """The human's command cost (our choice; see the module docstring)."""
    x0_low: Vector = (0.3, 0.0)
    """Lower corner of the evaluation start state."""
    x0_high: Vector = (0.5, 0.0)
    """Upper corner of the evaluation start state."""
    demo_x0_low: Vector = (-1.0, -1.0)
    """Lower corner of the demo start state (our choice; see the module docstring)."""
    demo_x0_high: Vector = (1.0, 1.0)
    """Upper corner of the demo start state (our choice)."""

    def validate(self) -> None:
        require(self.learned in ("B_omega", "B"), "lunar-lander: task.learned", "'B_omega' or 'B'", f"'{self.learned}'")
        super().validate()

    @property
    def _entries(self) -> list[int]:
        return [1] if self.learned == "B_omega" else [0, 1]

    @property
    def layout(self) -> ThetaLayout:
        idx = self._entries
        return ThetaLayout(tuple(B_NAMES[i] for i in idx), tuple(B_LOW[i] for i in idx), tuple(B_HIGH[i] for i in idx))

    @property
    def theta_star(self) -> Vector:
        return tuple(self.B_star[i] for i in self._entries)

    @property
    def theta_0(self) -> Vector:
        return tuple(self.B_0[i] for i in self._entries)

    def believed_B(self, theta: Tensor) -> Tensor:
        """(..., d) theta -> (..., 2) the whole B the human believes in."""
        if self.learned == "B":
            return theta
        return torch.cat([torch.full_like(theta, self.B_0[0]), theta], dim=-1)

    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        low, high = (self.demo_x0_low, self.demo_x0_high) if demo else (self.x0_low, self.x0_high)
        x = uniform(low, high, episodes, draws)
        state = TaskState(x, torch.zeros(episodes, dtype=torch.int64), torch.zeros_like(x))
        return state, self.initial_theta(episodes, draws, demo)

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return state.x @ self.tensor(self.A).T + u * self.tensor(self.B_star)

    def _model(self, B: Tensor, batch: tuple[int, ...]) -> LQModel:
        return LQModel(
            A=self.tensor(self.A),
            B=B.unsqueeze(-1),  # (..., 2, 1)
            Q=diag(self.tensor(self.Q)),
            R=self.tensor(((self.R,),)),
            x_goal=torch.zeros(*batch, self.n, dtype=B.dtype),
            u_offset=torch.zeros(*batch, self.m, dtype=B.dtype),
        )

    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        E = theta.shape[0]
        model = self._model(self.believed_B(theta)[:, None, :], (E, 1))
        return HumanModel(model, torch.zeros(E, 1, dtype=theta.dtype))

    def predict(self, theta: Tensor, state: TaskState, u: Tensor) -> Tensor:
        return state.x @ self.tensor(self.A).T + u * self.believed_B(theta)

    def true_model(self, state: TaskState) -> LQModel:
        return self._model(self.tensor(self.B_star), (state.x.shape[0],))

    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        return quad(diag(self.tensor(self.Q)), state.x) + self.R * u.square().sum(-1)
