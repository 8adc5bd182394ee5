"""Roll out simulated humans under shared control, all episodes at once.

Each step: the human draws uH under theta_t; the robot picks a correction a (uR = uH + a, so
a robot that returns zero does not intervene); the executed command is
u = alpha uR + (1 - alpha) uH = uH + alpha a (paper, eq. 6); the true dynamics give x_{t+1};
the learner turns (x_t, uH_t, u_t, x_{t+1}) into theta_{t+1}.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.learners import Learner
from midle_cli.tasks import Task, TaskState


class Robot(Protocol):
    """Anything that picks the robot's correction a for a batch of episodes."""

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        """Correction a (E, m) at step t from the state and the human's command uH (E, m).

        ``theta`` (E, d) is the human's true internal model; only an oracle may look at it.
        """
        ...

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        """What the robot sees of the step it took part in.

        A robot whose belief reads the command before the step's next state may also have ``heed(state, u_h, u)``: the part of
        observe that needs no x_{t+1}, which a live server runs between steps (observe then skips it).
        """
        ...

    def belief(self) -> Tensor | None:
        """The robot's current estimate of theta (E, d), or None when it holds none."""
        ...


class Dynamics(Protocol):
    """The true physics of a task: the task's own linear model, or a simulator (e.g. MuJoCo)."""

    def reset(self, state: TaskState) -> TaskState:
        """Place every episode at its start; returns the measured start state."""
        ...

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        """Apply executed commands (E, m) for one step; returns the measured x_{t+1} (E, n)."""
        ...


class LinearDynamics:
    """The task's own linear model of the physics (the default)."""

    def __init__(self, task: Task):
        self.task = task

    def reset(self, state: TaskState) -> TaskState:
        return state

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return self.task.next_state(state, u)


class OpenLoop:
    """A robot that learns nothing from what it sees and holds no estimate of theta (demo robots, Random, Passive)."""

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        """Nothing: what it sees changes nothing it does."""

    def belief(self) -> Tensor | None:
        """None: it holds no estimate of theta."""
        return None


class RandomCorrection(OpenLoop):
    """a ~ N(0, scale^2 I), clipped to the task's bound: the demos' randomised robot and the Random baseline."""

    def __init__(self, task: Task, scale: float, draws: Draws | torch.Generator):
        self.task, self.scale, self.draws = task, scale, Draws.of(draws)

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        a = self.scale * self.draws.normal(*u_h.shape)
        return a.clamp(-self.task.action_bound, self.task.action_bound)


class Trajectory(NamedTuple):
    """A batch of rolled-out episodes; every field is (E, T, ...)."""

    x: Tensor  # (E, T, n) x_t
    x_next: Tensor  # (E, T, n) x_{t+1}
    goal: Tensor  # (E, T, n)
    u_h: Tensor  # (E, T, m) the human's command
    u_r: Tensor  # (E, T, m) the robot's command uR = uH + a
    u: Tensor  # (E, T, m) executed
    theta: Tensor  # (E, T, d) theta_t under which uH_t was drawn
    theta_next: Tensor  # (E, T, d) theta_{t+1}, after the learner saw step t
    theta_hat: Tensor  # (E, T, d) the robot's belief about theta_t when it acted (NaN: none)
    phase: Tensor  # (E, T) goal index


def rollout(
    task: Task,
    learner: Learner,
    robot: Robot,
    state: TaskState,
    theta0: Tensor,
    steps: int,
    alpha: float,
    draws: Draws | torch.Generator,
    progress: Callable[[int], None] | None = None,
    dynamics: Dynamics | None = None,
) -> Trajectory:
    """Simulate ``steps`` steps of E episodes from ``state`` with initial thetas (E, d).

    ``dynamics`` defaults to the task's linear physics.
    """
    dynamics = dynamics or LinearDynamics(task)
    state = dynamics.reset(state)
    ls = learner.init(theta0)
    rows: dict[str, list[Tensor]] = {k: [] for k in Trajectory._fields}
    for t in range(steps):
        u_h = learner.act(ls, state, draws)
        a = robot.act(t, state, u_h, ls.theta)
        belief = robot.belief()  # what the robot believed about theta_t when it acted
        u = u_h + alpha * a
        x_next = dynamics.next_state(state, u)
        next_state = task.advance(state, x_next)
        robot.observe(state, u_h, u, next_state)
        theta = ls.theta
        ls = learner.update(ls, state, u_h, u, next_state.x)
        hat = torch.full_like(theta, float("nan")) if belief is None else belief
        for key, value in (
            ("x", state.x), ("x_next", next_state.x), ("goal", state.goal), ("u_h", u_h), ("u_r", u_h + a), ("u", u),
            ("theta", theta), ("theta_next", ls.theta), ("theta_hat", hat), ("phase", state.phase),
        ):
            rows[key].append(value)
        state = next_state
        if progress is not None:
            progress(t + 1)
    return Trajectory(**{k: torch.stack(v, dim=1) for k, v in rows.items()})
