"""Robot Arm Teleoperation: trace a diamond of goals with an arm whose motor lags.

State x: end-effector position (m, 3); command u: end-effector velocity command (3).
True dynamics (paper, 6.1): x' = A* x + B* (u - sign(x - x_g) * w*), A* = I,
B* = diag(0.4, 0.4, 0.4); the defective motor makes the arm lag along one axis:
w* = bias * e_axis with bias = -0.15 (paper) and the axis set by the condition, `bias-x`
(the paper's w* = [-0.15, 0, 0]) or `bias-y` (the user study's second robot).

The goals are the user study's diamond, traced counter-clockwise in a horizontal plane
(centre, radius: our choice); the goal advances when the end effector is within
`goal_tolerance` of it, cycling around the diamond. theta = (B_xx, B_yy, w_x, w_y): the
human's belief about the in-plane responsiveness and bias (4 outputs, paper appendix C);
B_zz is known to the human because the path never leaves the plane. Q = I, R, beta, the
start belief (an over-responsive, unbiased arm) and the demo ranges are our choices.

Demos (simulate.robot = "structured", the default) scale the human's in-plane commands by
k in [-demo_gain, demo_gain] and push against the goal error along x and y (the directions
that move B and w), held or ramped over an episode, plus the white noise of "noise"; theta_0
is jittered by demo_theta0_spread = 0.3 = max |theta* - theta_0| (B 0.7 -> 0.4), so that
demo starts reach theta*. Measured at seed 0, 50 demos: with white noise and one prior,
B_xx stays in [0.59, 0.70] in every frame; structured with the spread, [0.19, 0.99].

The human reveals B only through the LQ gain K(B), flat in B when commands are expensive:
with R = 0.5 a fit of f_phi from 50 demos kept B about 0.13 too low while tracking w well.
R = 0.2 makes K (about 1/B) informative.

The learner's step (prediction-error and threshold; the paper gives the rule, not its scale).
One prediction error r moves w_i by eta 2 r B^_i and B_i by eta 2 r (uH_i - s_i w^_i): under
Passive Learn at the defaults the mean squared factor is 0.42-0.45 for w and 0.010-0.011 for
B, so with one eta (0.2, before) w absorbs the error, B goes 0.7 -> 0.62 in an episode and
97 % of the final squared error is in B. The step is therefore preconditioned by the inverse
of that diagonal (a diagonal Gauss-Newton step): step_scale = (40, 40, 1, 1), B's ratio
37-45 rounded, and eta = 0.1 keeps the mean fraction of the error corrected per step at
the one-eta rule's 0.17 (2 eta sum_j s_j E[J_j^2]). Measured (200 Passive episodes, seed
0): theta-error AUC 29.6 -> 15.9, B's share of the final squared error 0.97 -> 0.81. It also
makes the robot's effect on B visible in commands: over held-out episodes of the switching
robot the true change of B_xx varies by std 0.03 (one eta) against 0.18 (scaled), while
the Cramer-Rao std of B_xx from an episode's last 20 commands is 0.12 / 0.10; with one eta
no model of the commands could follow the response in B. ``likelihood`` stays the
paper's plain rule (one eta): under Passive Learn it cannot move (the score of the human's
own draw has mean zero: AUC 36.0), and an exaggerating robot (a = 2 uH) drives w to its
bound while B only reaches 0.55. ``--set learner.step_scale=[]`` gives the plain rule here.

The correction bound action_bound = 0.3 lets the robot change the executed command by
alpha 0.3 = 0.15 m/s per axis, about half the human's typical in-plane command (rms 0.25
along x, Passive): the human keeps most of the control (a shared-control choice, not set
from teaching results).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.lq import LQModel
from midle_cli.tasks.base import ZOO, HumanModel, Task, TaskState, ThetaLayout, Vector, diag, quad, uniform

STEP_SCALE = (40.0, 40.0, 1.0, 1.0)  # B's step over w's: the ratio of their mean squared gradients (37-45, Passive, defaults)
NOISE = 0.02  # std of a step's state change the human puts down to noise: alpha B* assist_scale = 0.5 * 0.4 * 0.1 per axis


@dataclass(frozen=True)
class RobotArm(Task):
    """The paper's Robot Arm teleoperation teaching task (theta = in-plane diag B and w)."""

    name: ClassVar[str] = "robot-arm"
    learners: ClassVar[tuple[str, ...]] = ("prediction-error", "likelihood", "threshold", *ZOO)
    default_learner: ClassVar[str] = "prediction-error"
    learner_defaults: ClassVar[dict[str, dict[str, float | str | tuple[float, ...]]]] = {
        "prediction-error": {"eta": 0.1, "step_scale": STEP_SCALE},
        "likelihood": {"eta": 0.0002},
        "threshold": {"eta": 0.1, "epsilon": 0.005, "rule": "prediction-error", "step_scale": STEP_SCALE},
        # the zoo (docs/learners.md): prediction-error's eta and step_scale wherever a family takes its step
        "decaying": {"eta": 0.1, "step_scale": STEP_SCALE, "tau": 80.0},  # the rate halves over one episode (80 steps)
        "forgetting": {"eta": 0.1, "step_scale": STEP_SCALE, "forget": 0.0125},  # time constant of one episode, 1 / 80 steps
        "huber": {"eta": 0.1, "step_scale": STEP_SCALE, "delta": 0.027},  # 1.345 sigma, sigma = NOISE (Huber's constant)
        "sign": {"eta": 0.00375},  # demo_theta0_spread / steps = 0.3 / 80: right signs cover max |theta* - theta_0| in an episode
        "kalman": {"eta": 1.0, "noise": NOISE, "prior_std": 0.173},  # prior: std of the demos' U(-0.3, 0.3) jitter of theta_0
        "attention": {"eta": 0.1, "step_scale": STEP_SCALE},
    }
    n: ClassVar[int] = 3
    m: ClassVar[int] = 3
    conditions: ClassVar[tuple[str, ...]] = ("bias-x", "bias-y")
    positive: ClassVar[tuple[str, ...]] = ("R", "B_star")

    steps: int = 80
    dt: float = 0.2
    beta: float = 200.0
    condition: str = "bias-x"
    assist_scale: float = 0.1
    action_bound: float = 0.3
    demo_theta0_spread: float = 0.3
    B_star: Vector = (0.4, 0.4, 0.4)
    """Diagonal of the true input matrix B* (paper)."""
    bias: float = -0.15
    """Signed magnitude of w* along the defect axis (paper: w* = [-0.15, 0, 0])."""
    theta_0: Vector = (0.7, 0.7, 0.0, 0.0)  # type: ignore[assignment]
    """The human's initial (B_xx, B_yy, w_x, w_y) in evaluation episodes (our choice)."""
    R: float = 0.2
    """The human's command cost R = r I (Q = I) (our choice: a cheap command makes the gain reveal B)."""
    centre: Vector = (0.5, 0.0, 0.2)
    """Centre of the goal diamond (m) (our choice)."""
    radius: float = 0.15
    """Distance of each goal from the centre (m) (our choice)."""
    goal_tolerance: float = 0.03
    """Distance at which a goal counts as reached (m) (our choice)."""
    start_spread: float = 0.02
    """Half-width of the uniform jitter of the evaluation start around the last goal (m)."""
    demo_spread: float = 0.3
    """Half-width of the demo start box around the centre, in x and y (m)."""
    theta_low: Vector = (0.05, 0.05, -0.5, -0.5)
    """Lower bound of theta; B > 0 keeps the human's model stabilisable."""
    theta_high: Vector = (1.5, 1.5, 0.5, 0.5)
    """Upper bound of theta."""

    def validate(self) -> None:
        super().validate()
        if not min(self.theta_low[:2]) > 0:
            raise UsageError(f"robot-arm: task.theta_low must keep B_xx and B_yy > 0 (a believed B of 0 has no LQ solution), "
                             f"got {list(self.theta_low)}; fix: e.g. --set task.theta_low=[0.05,0.05,-0.5,-0.5] (the default)")

    @property
    def layout(self) -> ThetaLayout:
        return ThetaLayout(("B_xx", "B_yy", "w_x", "w_y"), self.theta_low, self.theta_high)

    @property
    def w_star(self) -> Vector:
        """The true bias vector w* (3)."""
        axis = {"bias-x": 0, "bias-y": 1}[self.condition]
        return tuple(self.bias if i == axis else 0.0 for i in range(3))

    @property
    def theta_star(self) -> Vector:
        return (self.B_star[0], self.B_star[1], self.w_star[0], self.w_star[1])

    def goals(self) -> Tensor:
        """(4, 3) the diamond's corners in counter-clockwise order, starting at +x."""
        c = self.tensor(self.centre)
        r = self.radius
        offsets = self.tensor(((r, 0.0, 0.0), (0.0, r, 0.0), (-r, 0.0, 0.0), (0.0, -r, 0.0)))
        return c + offsets

    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        if demo:
            s = self.demo_spread
            x = self.tensor(self.centre) + uniform((-s, -s, 0.0), (s, s, 0.0), episodes, draws)
            phase = (4 * Draws.of(draws).uniform(episodes, 1)[:, 0]).long().clamp(max=3)
        else:
            s = self.start_spread
            x = self.goals()[3] + uniform((-s, -s, 0.0), (s, s, 0.0), episodes, draws)
            phase = torch.zeros(episodes, dtype=torch.int64)
        return TaskState(x, phase, self.goals()[phase]), self.initial_theta(episodes, draws, demo)

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        w = self.tensor(self.w_star)
        return state.x + self.tensor(self.B_star) * (u - torch.sign(state.x - state.goal) * w)

    def advance(self, state: TaskState, x_next: Tensor) -> TaskState:
        reached = (x_next - state.goal).norm(dim=-1) < self.goal_tolerance
        phase = torch.where(reached, (state.phase + 1) % 4, state.phase)
        return TaskState(x_next, phase, self.goals()[phase])

    def correction_basis(self, state: TaskState, u_h: Tensor) -> Tensor:
        """Scalings of the in-plane commands (move B_xx, B_yy) and pushes against the goal error (move w_x, w_y)."""
        zeros = torch.zeros_like(u_h[:, 0])
        side = torch.sign(state.x - state.goal)
        terms = [self.demo_gain * u_h[:, 0], self.demo_gain * u_h[:, 1], self.action_bound * side[:, 0], self.action_bound * side[:, 1]]
        axes = [0, 1, 0, 1]
        rows = [torch.stack([v if i == axis else zeros for i in range(3)], dim=-1) for v, axis in zip(terms, axes)]
        return torch.stack(rows, dim=1)  # (E, 4, 3)

    def _believed(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """(E, 3) diag B and (E, 3) w the human believes in."""
        zeros = torch.zeros_like(theta[:, :1])
        B = torch.cat([theta[:, :2], torch.full_like(zeros, self.B_star[2])], dim=-1)
        w = torch.cat([theta[:, 2:], zeros], dim=-1)
        return B, w

    def _model(self, B_diag: Tensor, w: Tensor, state: TaskState) -> LQModel:
        goal = state.goal
        eye = torch.eye(3, dtype=B_diag.dtype)
        return LQModel(
            A=eye,
            B=diag(B_diag),
            Q=eye,
            R=self.R * eye,
            x_goal=goal,
            u_offset=torch.sign(state.x - goal) * w,
        )

    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        B, w = self._believed(theta)
        model = self._model(B, w, state)
        model = LQModel(model.A, model.B[:, None], model.Q, model.R, model.x_goal[:, None], model.u_offset[:, None])
        return HumanModel(model, torch.zeros(theta.shape[0], 1, dtype=theta.dtype))

    def predict(self, theta: Tensor, state: TaskState, u: Tensor) -> Tensor:
        B, w = self._believed(theta)
        return state.x + B * (u - torch.sign(state.x - state.goal) * w)

    def true_model(self, state: TaskState) -> LQModel:
        return self._model(self.tensor(self.B_star), self.tensor(self.w_star), state)

    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        e = state.x - state.goal
        return quad(torch.eye(3, dtype=e.dtype), e) + self.R * u.square().sum(-1)
