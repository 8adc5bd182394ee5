"""The demos' robots: random corrections chosen to cover how a robot can move theta.

``noise`` is white noise a ~ N(0, assist_scale^2 I) at every step: zero-mean, so over an
episode it barely moves the human's internal model away from its unassisted course.
``structured`` draws, per episode, weights c for the task's ``correction_basis`` (the
corrections that move theta, e.g. scaling the human's command or pushing towards a tray)
and holds them for the whole episode or ramps them linearly to a second draw, then adds
the same white noise:

    a_t = clip(sum_j c_j(t) basis_j(x_t, uH_t) + N(0, assist_scale^2 I), -bound, bound)

so that the demos show the changes of theta that teaching must cause, in both directions.
``switching`` uses the same basis with weights redrawn every quarter of the episode (steps
with no ramp and no noise): a robot of another family, for scoring a model on episodes
unlike the ones it was fitted to.
"""

from __future__ import annotations

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import one_of
from midle_cli.learners import Learner, LearnerConfig
from midle_cli.rollout import OpenLoop, RandomCorrection, Robot, Trajectory, rollout
from midle_cli.tasks import Task, TaskState

DEMO_ROBOTS = ("structured", "noise", "switching")
RESPONSE_STREAM_OFFSET = 2_000_003  # held-out response episodes draw from the demos' seed + this, apart from the demos' stream
HELD_FRACTION = 0.5  # half the episodes hold one correction; the rest ramp between two
SWITCHES = 4  # the switching robot holds each draw for a quarter of the episode


def check_demo_robot(name: str) -> None:
    """A usage error unless ``name`` is one of DEMO_ROBOTS (the simulate.robot setting)."""
    one_of("simulate.robot", name, DEMO_ROBOTS, "--set simulate.robot=structured")


def correction_weights(task: Task, episodes: int, terms: int, draws: Draws) -> Tensor:
    """(E, J) weights of the basis terms: each U(-1, 1) ("mix"), or one term at U(0, 1) ("one")."""
    if task.correction_choice == "mix":
        return 2.0 * draws.uniform(episodes, terms) - 1.0
    pick = draws.categorical(torch.full((episodes, terms), 1.0 / terms, dtype=torch.float64))  # (E,)
    strength = draws.uniform(episodes, 1)
    return torch.nn.functional.one_hot(pick, terms).double() * strength


def demo_robot(name: str, task: Task, state: TaskState, draws: Draws | torch.Generator) -> Robot:
    """The demo robot of family ``name`` (one of DEMO_ROBOTS) for episodes starting at ``state``."""
    if name == "noise":
        return RandomCorrection(task, task.assist_scale, draws)
    return StructuredCorrection(task, state, task.steps, draws, switching=name == "switching")


class StructuredCorrection(OpenLoop):
    """Per-episode weights of the task's correction basis, held or ramped, plus white noise."""

    def __init__(self, task: Task, state: TaskState, steps: int, draws: Draws | torch.Generator, switching: bool = False):
        self.task, self.steps, self.draws, self.switching = task, steps, Draws.of(draws), switching
        E = state.x.shape[0]
        terms = task.correction_basis(state, torch.zeros(E, task.m, dtype=state.x.dtype)).shape[1]
        self.c_start = correction_weights(task, E, terms, self.draws)  # (E, J)
        c_end = correction_weights(task, E, terms, self.draws)
        held = self.draws.uniform(E, 1) < HELD_FRACTION
        self.c_end = torch.where(held, self.c_start, c_end)  # (E, J)
        self.pieces = [correction_weights(task, E, terms, self.draws) for _ in range(SWITCHES)] if switching else []

    def weights(self, t: int) -> Tensor:
        """(E, J) the weights at step t: linear from the start to the end draw, or the current piece's draw."""
        if self.switching:
            return self.pieces[min(t * SWITCHES // max(self.steps, 1), SWITCHES - 1)]
        w = t / max(self.steps - 1, 1)
        return self.c_start + w * (self.c_end - self.c_start)

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        """The correction a (E, m): the weighted basis plus white noise, clipped to the task's bound."""
        basis = self.task.correction_basis(state, u_h)  # (E, J, m)
        a = (self.weights(t)[:, :, None] * basis).sum(1)
        if not self.switching:
            a = a + self.task.assist_scale * self.draws.normal(*u_h.shape)
        return a.clamp(-self.task.action_bound, self.task.action_bound)


def other_robot(demos_robot: str) -> str:
    """The robot family held-out response episodes use: switching, or structured for demos made by switching."""
    return "structured" if demos_robot == "switching" else "switching"


def heldout_episodes(task: Task, learner: LearnerConfig, robot: str, episodes: int, alpha: float, seed: int) -> Trajectory:
    """Episodes from the demos' start box under one prior theta_0 (so their changes of theta come from the robot), with ``robot``."""
    task = task.replace(demo_theta0_spread=0.0)
    generator = torch.Generator().manual_seed(seed + RESPONSE_STREAM_OFFSET)
    state, theta0 = task.initial(episodes, generator, demo=True)
    return rollout(task, Learner(task, learner), demo_robot(robot, task, state, generator), state, theta0, task.steps, alpha, generator)
