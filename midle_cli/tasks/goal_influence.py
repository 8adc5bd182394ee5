"""Goal Influence: the human wants one tray; only another is empty enough.

State x: end-effector position (m, 3); command u: velocity command (3). The human knows the
bias-free arm dynamics x' = x + B u, B = 0.4 I (paper, 6.2: the bias-free Robot Arm).
theta = (b_1, b_2): the human's belief over three trays, b_3 = 1 - b_1 - b_2 implied
(2 outputs, paper appendix C). The human acts under the belief: P(u | x) = sum_g b_g
P(u | x; goal g) (paper, footnote on Bayesian humans), each component an LQ Boltzmann
policy regulating to its tray with Q = I, R = r I. The robot knows the empty tray and is
rewarded -(x - g*)'Q(x - g*) - u'Ru - ||u - uH||^2 (paper). Tray positions, start, belief,
R and beta are our choices.

Demos (simulate.robot = "structured", the default) push towards one randomly drawn tray per
episode at a random strength up to action_bound, held or ramped, plus white noise; theta_0
is jittered by demo_theta0_spread = 0.8 = max |theta* - theta_0| (b_1 0.8 -> 0). Measured at
seed 0, 50 demos, one prior: under white noise alone every belief drifts to tray 1 (b_3
never rises); under structured pushes b_1 ranges over [0, 1] and b_2 over [0, 0.85].

Why Learning Assist paid in task cost (4.05 against Static Assist's 2.22) when its f_phi was fitted
to white-noise demos: that f_phi held b_3 at 0.01-0.02 under every robot, so in its MDP the human
never gave in. Fitted to the structured demos (seed 0, 50 demos, 50 epochs), f_phi follows the
rise: under a full push towards tray 3 the true b_3 goes 0.10 -> 0.65 over the 40 steps and f_phi's
0.17 -> 0.71 (too fast early: 0.32 against 0.12 at step 5). The reward's cost term ranks the robots
alike in the three MDPs (mean return of 256 episodes; f_phi / true learner / theta held at theta_0):
a push proportional to the distance to u* (a = k (u* - uH) / alpha) at k = 0.5 scores -3.5 / -5.0 /
-7.1, at k = 1 -3.8 / -5.0 / -7.6, a constant full-bound push towards tray 3 -10.7 / -10.4 / -10.7
(it overshoots the tray: task cost 8.0 against 2.2 at k = 1, for the same final b_3), no push
-13.1 / -16.6 / -15.0. So f_phi's MDP no longer rewards pushing all episode; it is optimistic (the
human gives in sooner than the truth).

What knowing that the human learns is worth (evaluation seeds 0-19 x 10 episodes, true learner):
the push a = k (u* - uH) / alpha has its best return at k = 0.6 with the belief held at theta_0
and at k = 0.7 with the Bayesian learner, and the larger gain lowers task cost 2.87 -> 2.49 and
theta-error AUC 23.9 -> 22.3. What moves Learning Assist's AUC from seed to seed is the fit more
than PPO (transformer f_phi): 18.9-19.7 with the seed-0 fit under three PPO seeds, 16.4-16.8 with
two other fits; the rule f_phi predicts b_3's change with a response slope of 0.01-0.08.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.lq import LQModel
from midle_cli.tasks.base import HumanModel, Task, TaskState, ThetaLayout, Vector, quad, uniform

PROBABILITY_FLOOR = 1e-6  # keeps log-probabilities finite: no tray is ever ruled out completely


@dataclass(frozen=True)
class GoalInfluence(Task):
    """The paper's Goal Influence assistance task (theta = the goal belief over trays)."""

    name: ClassVar[str] = "goal-influence"
    learners: ClassVar[tuple[str, ...]] = ("bayes", "likelihood")
    default_learner: ClassVar[str] = "bayes"
    learner_defaults: ClassVar[dict[str, dict[str, float | str | tuple[float, ...]]]] = {
        "bayes": {"eta": 0.05},
        "likelihood": {"eta": 0.002},
    }
    n: ClassVar[int] = 3
    m: ClassVar[int] = 3
    positive: ClassVar[tuple[str, ...]] = ("R", "B")
    correction_choice: ClassVar[str] = "one"

    steps: int = 40
    dt: float = 0.2
    beta: float = 20.0
    assist_scale: float = 0.2
    action_bound: float = 0.5
    demo_theta0_spread: float = 0.8
    trays: tuple[Vector, ...] = ((0.6, 0.3, 0.1), (0.6, 0.0, 0.1), (0.6, -0.3, 0.1))
    """Positions of the three trays (m) (our choice)."""
    empty_tray: int = 2
    """Index (0-based) of the only tray empty enough: the robot's goal g* (our choice)."""
    theta_0: Vector = (0.8, 0.1)  # type: ignore[assignment]
    """The human's initial goal belief theta (b_1, b_2) in evaluation episodes (our choice)."""
    B: float = 0.4
    """Responsiveness of the bias-free arm, B = b I (paper)."""
    R: float = 1.0
    """Command cost R = r I, for the human and the robot's task cost (Q = I) (our choice)."""
    x0: Vector = (0.2, 0.0, 0.4)
    """Evaluation start position (m) (our choice)."""
    start_spread: float = 0.02
    """Half-width of the uniform jitter of the start (m)."""
    demo_spread: float = 0.3
    """Half-width of the demo start box around x0 (m)."""

    def validate(self) -> None:
        super().validate()
        if not 0 <= self.empty_tray < len(self.trays):
            raise UsageError(f"goal-influence: task.empty_tray is a tray index 0..{len(self.trays) - 1}, got {self.empty_tray}")

    @property
    def layout(self) -> ThetaLayout:
        return ThetaLayout(("b_tray1", "b_tray2"), (0.0, 0.0), (1.0, 1.0), simplex=True, implied="b_tray3")

    @property
    def theta_star(self) -> Vector:
        return tuple(1.0 if i == self.empty_tray else 0.0 for i in range(2))

    def theta_set(self) -> Tensor:
        return self.tensor(((1.0, 0.0), (0.0, 1.0), (0.0, 0.0)))

    def prior_log_posterior(self, theta: Tensor) -> Tensor:
        # theta_set() holds the three one-hot beliefs, so the belief over it is theta itself.
        return _log_goal_probs(theta)

    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        s = self.demo_spread if demo else self.start_spread
        x = self.tensor(self.x0) + uniform((-s, -s, -s / 2), (s, s, s / 2), episodes, draws)
        theta = self.initial_theta(episodes, draws, demo)
        goal = self.tensor(self.trays[self.empty_tray]).expand_as(x).clone()
        return TaskState(x, torch.zeros(episodes, dtype=torch.int64), goal), theta

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return state.x + self.B * u

    def correction_basis(self, state: TaskState, u_h: Tensor) -> Tensor:
        """Pushes of full strength towards each tray: executed commands then look aimed at that tray."""
        to_tray = self.tensor(self.trays)[None] - state.x[:, None, :]  # (E, 3, 3)
        return self.action_bound * to_tray / to_tray.norm(dim=-1, keepdim=True).clamp_min(1e-9)

    def _model(self, x_goal: Tensor) -> LQModel:
        eye = torch.eye(3, dtype=x_goal.dtype)
        zeros_u = torch.zeros(x_goal.shape[:-1] + (self.m,), dtype=x_goal.dtype)
        return LQModel(eye, self.B * eye, eye, self.R * eye, x_goal, zeros_u)

    def frame_goal(self) -> Tensor:
        return self.tensor(self.trays[self.empty_tray])  # every episode's goal: the empty tray

    def executed_command(self, state: TaskState, x_next: Tensor) -> Tensor:
        return (x_next - state.x) / self.B  # x' = x + B u

    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        trays = self.tensor(self.trays)[None].expand(theta.shape[0], -1, -1)  # (E, 3, 3)
        return HumanModel(self._model(trays), _log_goal_probs(theta))

    def true_model(self, state: TaskState) -> LQModel:
        return self._model(state.goal)

    def robot_reward(self, theta: Tensor, state: TaskState, u: Tensor, u_h: Tensor) -> Tensor:
        return -self.task_cost(state, u) - (u - u_h).square().sum(-1)

    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        e = state.x - state.goal
        return quad(torch.eye(3, dtype=e.dtype), e) + self.R * u.square().sum(-1)


def _log_goal_probs(theta: Tensor) -> Tensor:
    """(E, 2) goal beliefs (b_1, b_2) -> (E, 3) log-probabilities of the three trays, floored."""
    probs = torch.cat([theta, 1.0 - theta.sum(-1, keepdim=True)], dim=-1).clamp_min(PROBABILITY_FLOOR)
    return torch.log(probs / probs.sum(-1, keepdim=True))
