"""A user-defined linear task: a lab's own robot, described by a task file instead of code.

True dynamics x' = A x + B (u - sign(x - x_g) * w), the robot arm's form with any sizes: A (n, n),
B (n, m) and an optional motor bias w (m; needs n = m when any entry is non-zero or learned).
The human regulates x to the current goal x_g with costs Q (n, n) and R (m, m) and rationality
beta, acting under believed A, B and w that equal the true ones except for the entries named in
``theta`` (``B[0,0]``, ``A[1,0]``, ``w[0]``, ...): those are the human's uncertain internal
model theta, with bounds ``theta_low`` / ``theta_high`` and start ``theta_0``; theta* is the
true value of each named entry. Goals are visited in sequence (the next once within
``goal_tolerance``, cycling); demos start in ``demo_centre +- demo_spread`` at a random goal,
evaluation episodes at ``start +- start_spread`` with the first goal. The robot's reward is the
arm's, -||theta - theta*||^2 - ||u - uH||^2.

Every default is the built-in robot arm's (condition bias-x) written in this form, so a task
file lists only what differs; `midle config show --task linear` prints them all.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.lq import LQModel
from midle_cli.lq.dare import MAX_STATES, stein_bytes
from midle_cli.tasks.base import HumanModel, Task, TaskState, ThetaLayout, Vector, quad, uniform

Matrix = tuple[Vector, ...]
ENTRY = re.compile(r"^(?:(?P<mat>[AB])\[(?P<i>\d+),\s*(?P<j>\d+)\]|w\[(?P<k>\d+)\])$")
ARM_GOALS: Matrix = ((0.65, 0.0, 0.2), (0.5, 0.15, 0.2), (0.35, 0.0, 0.2), (0.5, -0.15, 0.2))


def _eye(k: int, scale: float = 1.0) -> Matrix:
    return tuple(tuple(scale if i == j else 0.0 for j in range(k)) for i in range(k))


@dataclass(frozen=True)
class LinearTask(Task):
    """A linear teaching task defined by its constants (a task file), not by code."""

    name: ClassVar[str] = "linear"
    learners: ClassVar[tuple[str, ...]] = ("prediction-error", "likelihood", "threshold")
    free_length: ClassVar[tuple[str, ...]] = (
        "A", "B", "w", "Q", "R", "theta", "theta_low", "theta_high", "theta_0", "goals", "demo_centre", "demo_spread", "start",
        "start_spread", "state_names", "state_units", "command_names", "command_units", "step_scale")
    positive: ClassVar[tuple[str, ...]] = ("goal_tolerance",)

    steps: int = 80
    dt: float = 0.2
    beta: float = 200.0
    assist_scale: float = 0.1
    action_bound: float = 0.3
    label: str = "robot-arm (linear form)"
    """The robot's name in reports."""
    state_names: tuple[str, ...] = ("x", "y", "z")
    """One name per state entry."""
    state_units: tuple[str, ...] = ("m", "m", "m")
    """One unit per state entry (m, rad, ...): checked against logged states' scale."""
    command_names: tuple[str, ...] = ("vx", "vy", "vz")
    """One name per command entry."""
    command_units: tuple[str, ...] = ("m/s", "m/s", "m/s")
    """One unit per command entry."""
    A: Matrix = _eye(3)
    """True state matrix (n x n)."""
    B: Matrix = _eye(3, 0.4)
    """True input matrix (n x m)."""
    w: Vector = (-0.15, 0.0, 0.0)
    """True motor bias (m): x' = A x + B (u - sign(x - x_g) * w); zeros for none."""
    Q: Matrix = _eye(3)
    """The human's state cost (n x n, positive semi-definite)."""
    R: Matrix = _eye(3, 0.2)
    """The human's command cost (m x m, positive definite)."""
    theta: tuple[str, ...] = ("B[0,0]", "B[1,1]", "w[0]", "w[1]")
    """The entries of A, B or w the human is uncertain about: theta, in this order."""
    theta_low: Vector = (0.05, 0.05, -0.5, -0.5)
    """Lower bound of each theta entry."""
    theta_high: Vector = (1.5, 1.5, 0.5, 0.5)
    """Upper bound of each theta entry."""
    theta_0: Vector = (0.7, 0.7, 0.0, 0.0)  # type: ignore[assignment]
    """The human's initial internal model theta in evaluation episodes (and every demo's, unless demo_theta0_spread)."""
    demo_theta0_spread: float = 0.3
    """Jitter of theta_0 in demos, as the arm's (max |theta* - theta_0|), so time alone does not predict theta."""
    goals: Matrix = ARM_GOALS
    """Goal points (each n entries), visited in order and cycled."""
    goal_tolerance: float = 0.03
    """Distance at which a goal counts as reached."""
    demo_centre: Vector = (0.5, 0.0, 0.2)
    """Centre of the demos' start box (n)."""
    demo_spread: Vector = (0.3, 0.3, 0.0)
    """Half-width of the demos' start box per entry (n)."""
    start: Vector = (0.5, -0.15, 0.2)
    """Centre of the evaluation start (n)."""
    start_spread: Vector = (0.02, 0.02, 0.0)
    """Half-width of the evaluation start's jitter per entry (n)."""
    learner: str = "prediction-error"
    """The default learner."""
    eta: float = 0.2
    """Step size of the prediction-error and threshold learners."""
    eta_likelihood: float = 0.0002
    """Step size of the likelihood learner (its gradient scales with beta)."""
    epsilon: float = 0.005
    """The threshold learner's smallest step."""
    step_scale: Vector = ()
    """Per-theta-entry multipliers of eta for the prediction-error and threshold learners; empty: the plain rule."""

    @property  # type: ignore[misc]
    def n(self) -> int:  # type: ignore[override]
        """State dimension: the rows of A."""
        return len(self.A)

    @property  # type: ignore[misc]
    def m(self) -> int:  # type: ignore[override]
        """Command dimension: the columns of B."""
        return len(self.B[0]) if self.B else 0

    @property  # type: ignore[misc]
    def default_learner(self) -> str:  # type: ignore[override]
        """The task file's learner."""
        return self.learner

    @property  # type: ignore[misc]
    def learner_defaults(self) -> dict[str, dict[str, float | str | tuple[float, ...]]]:  # type: ignore[override]
        """Each learner's constants from the task file."""
        scale = {"step_scale": self.step_scale} if self.step_scale else {}
        return {"prediction-error": {"eta": self.eta, **scale}, "likelihood": {"eta": self.eta_likelihood},
                "threshold": {"eta": self.eta, "epsilon": self.epsilon, "rule": "prediction-error", **scale}}

    def validate(self) -> None:
        """Shapes, entries and costs, each problem naming the constant; then the base checks (bounds of theta*, theta_0)."""
        problems = self._problems()
        if problems:
            raise UsageError(f"{self.label}: " + "; ".join(problems))
        super().validate()

    def _problems(self) -> list[str]:
        n, m = self.n, self.m
        if max(n, m) > MAX_STATES:  # checked first: a larger task would spend minutes, or all memory, in its Riccati solves
            big = max(n, m)
            return [f"n = {n} states and m = {m} commands: at most {MAX_STATES} of each, since every Riccati solve holds a Stein "
                    f"system of n^2 x n^2 (at {big}: {stein_bytes(big) / 1e6:.4g} MB a thread, and about (n/{MAX_STATES})^6 = "
                    f"{(big / MAX_STATES) ** 6:.3g} times the work at {MAX_STATES}); fix: model at most {MAX_STATES} states and commands "
                    "(e.g. the joints the person moves)"]
        out = []
        shapes = {"A": (self.A, n, n), "B": (self.B, n, m), "Q": (self.Q, n, n), "R": (self.R, m, m)}
        for key, (value, rows, cols) in shapes.items():
            if len(value) != rows or any(len(r) != cols for r in value) or not rows or not cols:
                out.append(f"task.{key} must be {rows} x {cols} (n = {n} rows of A, m = {m} columns of B)")
        vectors = {"w": (self.w, m), "demo_centre": (self.demo_centre, n), "demo_spread": (self.demo_spread, n),
                   "start": (self.start, n), "start_spread": (self.start_spread, n), "state_names": (self.state_names, n),
                   "state_units": (self.state_units, n), "command_names": (self.command_names, m),
                   "command_units": (self.command_units, m)}
        out += [f"task.{k} needs {size} entries, got {len(v)}" for k, (v, size) in vectors.items() if len(v) != size]
        out += [f"task.goals[{i}] needs {n} entries, got {len(g)}" for i, g in enumerate(self.goals) if len(g) != n]
        if not self.goals:
            out.append("task.goals needs at least one point")
        if self.step_scale and (len(self.step_scale) != len(self.theta) or not all(v > 0 for v in self.step_scale)):
            out.append(f"task.step_scale needs one value > 0 per task.theta entry ({len(self.theta)}) or none, got {list(self.step_scale)}")
        if self.learner not in self.learners:
            out.append(f"task.learner must be one of {', '.join(self.learners)}, got '{self.learner}'")
        entries = [self._entry(e, out) for e in self.theta]
        if len(set(self.theta)) != len(self.theta):
            out.append(f"task.theta names an entry twice: {list(self.theta)}")
        uses_w = any(v != 0 for v in self.w) or any(e is not None and e[0] == "w" for e in entries)
        if uses_w and n != m:
            out.append(f"a motor bias w needs n = m (it is compared with sign(x - x_g)); got n = {n}, m = {m}: set task.w to zeros")
        if not out and not self._definite(self.R, strict=True):
            out.append("task.R must be symmetric positive definite")
        if not out and not self._definite(self.Q, strict=False):
            out.append("task.Q must be symmetric positive semi-definite")
        return out

    def _entry(self, text: str, problems: list[str]) -> tuple[str, int, int] | None:
        match = ENTRY.match(text.replace(" ", ""))
        if match is None:
            problems.append(f"task.theta entry '{text}' must be A[i,j], B[i,j] or w[k]")
            return None
        if match["k"] is not None:
            k = int(match["k"])
            if k >= self.m:
                problems.append(f"task.theta entry '{text}': w has {self.m} entries")
            return ("w", k, 0)
        mat, i, j = match["mat"], int(match["i"]), int(match["j"])
        cols = self.n if mat == "A" else self.m
        if i >= self.n or j >= cols:
            problems.append(f"task.theta entry '{text}': {mat} is {self.n} x {cols}")
        return (mat, i, j)

    @staticmethod
    def _definite(M: Matrix, strict: bool) -> bool:
        t = torch.tensor(M, dtype=torch.float64)
        if not torch.allclose(t, t.T):
            return False
        low = float(torch.linalg.eigvalsh(t).min())
        return low > 0 if strict else low >= -1e-12

    # ---- layout and constants -------------------------------------------------------
    @property
    def entries(self) -> list[tuple[str, int, int]]:
        """Each theta entry as (matrix, row, column); w entries have column 0."""
        parsed = [self._entry(e, []) for e in self.theta]
        return [e for e in parsed if e is not None]

    @property
    def layout(self) -> ThetaLayout:
        return ThetaLayout(tuple(self.theta), self.theta_low, self.theta_high)

    @property
    def theta_star(self) -> Vector:
        true = {"A": self.A, "B": self.B}
        return tuple(self.w[i] if mat == "w" else true[mat][i][j] for mat, i, j in self.entries)

    def goal_points(self) -> Tensor:
        """(G, n) the goal sequence."""
        return self.tensor(self.goals)

    # ---- episodes -------------------------------------------------------------------
    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        G = len(self.goals)
        if demo:
            s = self.demo_spread
            x = self.tensor(self.demo_centre) + uniform(tuple(-v for v in s), s, episodes, draws)
            phase = (G * Draws.of(draws).uniform(episodes, 1)[:, 0]).long().clamp(max=G - 1)
        else:
            s = self.start_spread
            x = self.tensor(self.start) + uniform(tuple(-v for v in s), s, episodes, draws)
            phase = torch.zeros(episodes, dtype=torch.int64)
        return TaskState(x, phase, self.goal_points()[phase]), self.initial_theta(episodes, draws, demo)

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        return self._step(self.tensor(self.A), self.tensor(self.B), self.tensor(self.w), state, u)

    def _step(self, A: Tensor, B: Tensor, w: Tensor, state: TaskState, u: Tensor) -> Tensor:
        """x' = A x + B (u - sign(x - x_g) * w) for (.., n, n), (.., n, m), (.., m) parameters: (E, n)."""
        v = u - self._sign(state) * w  # (E, m)
        return (A @ state.x.unsqueeze(-1)).squeeze(-1) + (B @ v.unsqueeze(-1)).squeeze(-1)

    def _sign(self, state: TaskState) -> Tensor:
        """sign(x - x_g) where a bias exists (n = m), zeros otherwise: (E, m)."""
        if self.n != self.m:
            return torch.zeros(state.x.shape[0], self.m, dtype=state.x.dtype)
        return torch.sign(state.x - state.goal)

    def correction_basis(self, state: TaskState, u_h: Tensor) -> Tensor:
        """Per theta entry, the demo robot's correction that moves it, as on the built-in arm: (E, J, m).

        A ``B[i,j]`` entry gets a scaling of command j (the actuator looks stronger or weaker), a
        ``w[i]`` entry a push against the goal error on command i (the bias looks larger or smaller);
        each command axis once per kind. ``A`` entries are not moved by the robot's command: a task
        whose theta holds only those keeps the default basis.
        """
        side = self._sign(state)  # (E, m)
        rows, seen = [], set()
        for mat, i, j in self.entries:
            axis = j if mat == "B" else i
            if mat == "A" or (mat, axis) in seen:
                continue
            seen.add((mat, axis))
            value = self.demo_gain * u_h[:, axis] if mat == "B" else self.action_bound * side[:, axis]
            row = torch.zeros_like(u_h)
            row[:, axis] = value
            rows.append(row)
        return torch.stack(rows, dim=1) if rows else super().correction_basis(state, u_h)

    def advance(self, state: TaskState, x_next: Tensor) -> TaskState:
        reached = (x_next - state.goal).norm(dim=-1) < self.goal_tolerance
        phase = torch.where(reached, (state.phase + 1) % len(self.goals), state.phase)
        return TaskState(x_next, phase, self.goal_points()[phase])

    def believed(self, theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A (E, n, n), B (E, n, m) and w (E, m) the human believes: the true ones with theta's entries in place."""
        E = theta.shape[0]
        mats = {"A": self.tensor(self.A).expand(E, -1, -1).clone(), "B": self.tensor(self.B).expand(E, -1, -1).clone(),
                "w": self.tensor(self.w).expand(E, -1).clone()}
        for k, (mat, i, j) in enumerate(self.entries):
            if mat == "w":
                mats["w"][:, i] = theta[:, k]
            else:
                mats[mat][:, i, j] = theta[:, k]
        return mats["A"], mats["B"], mats["w"]

    # ---- the human ------------------------------------------------------------------
    def _model(self, A: Tensor, B: Tensor, w: Tensor, state: TaskState) -> LQModel:
        return LQModel(A=A, B=B, Q=self.tensor(self.Q), R=self.tensor(self.R), x_goal=state.goal, u_offset=self._sign(state) * w)

    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        A, B, w = self.believed(theta)
        model = self._model(A[:, None], B[:, None], w, state)
        model = model._replace(x_goal=model.x_goal[:, None], u_offset=model.u_offset[:, None])
        return HumanModel(model, torch.zeros(theta.shape[0], 1, dtype=theta.dtype))

    def predict(self, theta: Tensor, state: TaskState, u: Tensor) -> Tensor:
        A, B, w = self.believed(theta)
        return self._step(A, B, w, state, u)

    def true_model(self, state: TaskState) -> LQModel:
        return self._model(self.tensor(self.A), self.tensor(self.B), self.tensor(self.w), state)

    # ---- the robot ------------------------------------------------------------------
    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        return quad(self.tensor(self.Q), state.x - state.goal) + quad(self.tensor(self.R), u)
