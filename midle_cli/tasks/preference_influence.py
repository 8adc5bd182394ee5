"""Preference Influence: the human reaches in a straight line; closing the horizontal error first grasps better.

State x: end-effector position (m, 3); command u: velocity command (3); bias-free arm
dynamics x' = x + B u, B = 0.4 I (paper, 6.2). theta = diag Q (3 outputs, paper appendix
C): how much the human weighs the error to the current goal along each axis. The human
starts with Q = I, which closes every axis at the same rate: a straight line (paper). The
robot knows Q*, whose shape (1, 1, 0.1) is the authors' goal-influence study-script weights:
it closes the horizontal error first and then descends onto the cup. Robot reward
-e'Q*e - u'R*u - ||u - uH||^2 with e = x - goal (paper), R* = R.

Why the task is built this way (measured at seed 0 with the task's closed-form LQ policy):

- Shape, not scale. Raising Q_xx and Q_yy or lowering Q_zz give nearly the same motion, so the
  commands pin down the shape of Q better than its size, and the learner could move either. The
  learner keeps trace(Q) at that of theta_0 (3): its gradient step is projected onto
  {sum theta = 3} within the bounds, and Q* is the authors' shape scaled to that trace,
  (1.43, 1.43, 0.14). theta's error is then an error of shape alone.
- Informative commands. At beta = 20 one 40-step reach pins each entry of diag Q down only to a
  Cramer-Rao std of 0.51-0.57 against a gap of 0.86 to Q*. beta = 200 (as on the lander and the
  arm) and 4 reaches per episode bring it to 0.11-0.15, and 0.10-0.11 with the trace held, below a
  third of the gap to Q* (0.14, 0.14, 0.29) (tests/test_preference_influence.py).
- Several reaches. An episode is 4 reaches of reach_steps = 20 steps: the goal alternates between
  the cup on the table and the raised hand-over point the arm starts at, on a clock (phase counts
  steps), so Q carries over and a preference taught on the first reach pays on the later ones.
  Goals on a clock, not on arrival, keep the task cost of a slow and a fast human comparable.
- The cost of the wrong preference. Under Q* a human who holds Q = I pays 3.49 per episode against
  3.21 for one who holds Q* (8.8 %, mean of 2000 episodes; about 2 of either is the Boltzmann
  noise). LQ costs are flat near their optimum; a larger gap needs a Q* far from the straight
  line in gain, such as (1.49, 1.49, 0.02) (14 %), which hardly descends within a reach.
- What knowing that the human learns is worth (evaluation seeds 0-19 x 10 episodes, true
  learner). An assistant closing a fixed share k of the gap to the optimal command,
  a = k (u*(Q*) - uH) / alpha, does best at k = 0.55 with a human held at theta_0 and at k = 0.6
  with the true learner: teaching pays back within the 4 reaches. Under the true learner the
  larger gain lowers task cost 2.824 -> 2.789 and theta-error AUC 61.7 -> 59.1, yet raises the
  return by only 0.0024 (-2.9976 -> -2.9952), while PPO's return moves by 0.03-0.1 between
  checkpoints: the reward hardly separates a learning-aware from a static assistant.
- What a planner can win (``teach --planner mpc``; evaluation seeds 0-3 x 10 episodes). Assisting a
  human who holds Q* from the first step costs 2.158, one who starts at Q = I 2.204 (per-seed means
  spread by 0.004): 2 %, the most any teaching can take off the task cost. A plan of 10 steps, half
  a reach, sees none of it (Learning Assist through f_phi 2.203); one of 40, a cycle of the two
  goals, so that what is taught on this reach pays on the next visit of each goal, 2.179 against
  Static Assist's 2.202 (claims chain ``preference-mpc``).

Learners: ``likelihood`` (the paper's gradient rule, trace-preserving; eta = 0.01: a robot that
executes u*(Q*) moves Q_zz from 1.0 to 0.26 within one episode, while under Passive theta drifts
by a std of 0.07 in 80 steps; eta = 0.003 reached only 0.71) and ``bayes``
over the 3^3 grid of bayes_grid values per axis, each scaled to trace 3 (duplicates removed: 25
shapes, holding theta_0 and Q*), starting from a Gaussian kernel around theta_0. Cup, hand-over
point, R and the bounds are our choices.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError, require
from midle_cli.lq import LQModel
from midle_cli.tasks.base import HumanModel, Task, TaskState, ThetaLayout, Vector, diag, quad, uniform

SHAPE_DIGITS = 9  # grid shapes equal to this many decimals are one shape


@dataclass(frozen=True)
class PreferenceInfluence(Task):
    """The paper's Preference Influence assistance task (theta = diag Q, trace held fixed)."""

    name: ClassVar[str] = "preference-influence"
    learners: ClassVar[tuple[str, ...]] = ("likelihood", "bayes")
    default_learner: ClassVar[str] = "likelihood"
    learner_defaults: ClassVar[dict[str, dict[str, float | str | tuple[float, ...]]]] = {
        "likelihood": {"eta": 0.01},
        "bayes": {"eta": 0.05},
    }
    n: ClassVar[int] = 3
    m: ClassVar[int] = 3
    positive: ClassVar[tuple[str, ...]] = ("R", "B", "theta_low")
    free_length: ClassVar[tuple[str, ...]] = ("bayes_grid", "goals")

    steps: int = 80
    dt: float = 0.2
    beta: float = 200.0
    assist_scale: float = 0.1
    action_bound: float = 0.5
    demo_theta0_spread: float = 0.86
    theta_star: Vector = (1.43, 1.43, 0.14)  # type: ignore[assignment]
    """Q* diagonal the robot knows grasps well: the authors' study-script shape (1, 1, 0.1) at trace 3."""
    theta_0: Vector = (1.0, 1.0, 1.0)  # type: ignore[assignment]
    """The human's initial diag Q: a straight-line reach (paper); its sum is the trace theta keeps."""
    B: float = 0.4
    """Responsiveness of the bias-free arm, B = b I (paper)."""
    R: float = 1.0
    """Command cost R = R* = r I (our choice)."""
    goals: tuple[Vector, ...] = ((0.6, 0.0, 0.05), (0.2, 0.3, 0.35))
    """The cup and the raised hand-over point (m), visited in turn (our choice)."""
    reach_steps: int = 20
    """Steps per reach: the goal moves on every reach_steps steps (our choice)."""
    x0: Vector = (0.2, 0.3, 0.35)
    """Evaluation start position (m): the hand-over point (our choice)."""
    start_spread: float = 0.02
    """Half-width of the uniform jitter of the start (m)."""
    demo_spread: float = 0.25
    """Half-width of the demo start box around x0 (m)."""
    theta_low: Vector = (0.05, 0.05, 0.05)
    """Lower bound of diag Q (keeps Q positive)."""
    theta_high: Vector = (2.0, 2.0, 2.0)
    """Upper bound of diag Q."""
    bayes_grid: Vector = (0.1, 0.55, 1.0)
    """Values per axis of the grid whose shapes (scaled to the trace) the Bayesian learner's posterior ranges over."""
    bayes_prior_width: float = 0.3
    """Width of the Gaussian kernel that turns theta_0 into the Bayesian prior."""

    def validate(self) -> None:
        super().validate()
        trace, star = sum(self.theta_0), sum(self.theta_star)
        if abs(trace - star) > 1e-6:
            raise UsageError(f"preference-influence: task.theta_star must have the trace of task.theta_0 ({trace:g}: theta is "
                             f"diag Q at a fixed trace), got {list(self.theta_star)} summing to {star:g}; fix: scale theta_star to sum {trace:g}")
        if not (self.goals and all(len(g) == 3 for g in self.goals)):
            raise UsageError(f"preference-influence: task.goals needs one or more positions of 3 values, got {list(self.goals)}")
        require(self.reach_steps >= 1, "preference-influence: task.reach_steps", ">= 1", self.reach_steps)

    @property
    def layout(self) -> ThetaLayout:
        return ThetaLayout(("Q_xx", "Q_yy", "Q_zz"), self.theta_low, self.theta_high, total=float(sum(self.theta_0)))

    def theta_set(self) -> Tensor:
        grid = self.tensor(tuple(itertools.product(self.bayes_grid, repeat=3)))  # (G^3, 3)
        shapes = grid * (sum(self.theta_0) / grid.sum(-1, keepdim=True))
        return torch.unique(torch.round(shapes, decimals=SHAPE_DIGITS), dim=0)  # (K, 3) distinct shapes

    def prior_log_posterior(self, theta: Tensor) -> Tensor:
        sq_dist = (theta[:, None, :] - self.theta_set()[None]).square().sum(-1)  # (E, K)
        return torch.log_softmax(-0.5 * sq_dist / self.bayes_prior_width**2, dim=-1)

    def goal_at(self, phase: Tensor) -> Tensor:
        """(E, 3) the goal of each episode after ``phase`` (E,) steps."""
        index = (phase // self.reach_steps) % len(self.goals)
        return self.tensor(self.goals)[index]

    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        s = self.demo_spread if demo else self.start_spread
        x = self.tensor(self.x0) + uniform((-s, -s, -s / 2), (s, s, s / 2), episodes, draws)
        theta = self.initial_theta(episodes, draws, demo)
        phase = torch.zeros(episodes, dtype=torch.int64)
        return TaskState(x, phase, self.goal_at(phase)), theta

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return state.x + self.B * u

    def advance(self, state: TaskState, x_next: Tensor) -> TaskState:
        phase = state.phase + 1
        return TaskState(x_next, phase, self.goal_at(phase))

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
