"""What every task provides: true dynamics, the human's internal model, theta layout, rewards.

A task is a frozen dataclass of constants (every one a config value, documented where it is
defined) whose methods are stateless, batched functions of (state, theta, draws). The
human's internal model is an LQ mixture: one component for most tasks, one per candidate
goal where theta is a goal belief (a probability for each goal).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import torch
from torch import Tensor

from midle_cli import lq
from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.lq import LQModel

DTYPE = torch.float64
MIN_DT, MAX_DT = 1e-4, 3600.0  # a control step from 0.1 ms to an hour: outside it, timestamps and rates leave float32
Vector = tuple[float, ...]
ZOO = ("decaying", "forgetting", "huber", "sign", "kalman", "attention")
"""The learner zoo's families beyond the paper's and the authors' rules (midle_cli.learners), which the lander and the arm list."""


class ThetaLayout(NamedTuple):
    """Names and bounds of theta, and whether it holds probabilities (the first d of d + 1, a goal belief)."""

    names: tuple[str, ...]
    low: Vector
    high: Vector
    simplex: bool = False
    implied: str = ""
    """Name of the last probability, 1 minus the others (simplex layouts)."""
    total: float = 0.0
    """Fixed sum of the entries (> 0: theta keeps this sum, e.g. a trace-normalised diag Q; 0: no constraint)."""

    @property
    def dim(self) -> int:
        """Number of theta entries."""
        return len(self.names)

    def with_implied(self, theta: Tensor) -> tuple[tuple[str, ...], Tensor]:
        """Names and (..., d or d + 1) values of theta with the implied last probability of a simplex layout appended."""
        if not self.simplex:
            return self.names, theta
        return (*self.names, self.implied or f"theta_{self.dim + 1}"), torch.cat([theta, 1.0 - theta.sum(-1, keepdim=True)], dim=-1)

    def project(self, theta: Tensor) -> Tensor:
        """Map (..., d) values into the layout's bounds (clamp; simplex projection for probabilities)."""
        low = torch.tensor(self.low, dtype=theta.dtype, device=theta.device)
        high = torch.tensor(self.high, dtype=theta.dtype, device=theta.device)
        if self.total > 0:
            return _project_capped_sum(theta, low, high, self.total)
        if not self.simplex:
            return torch.maximum(torch.minimum(theta, high), low)
        full = torch.cat([theta, 1.0 - theta.sum(-1, keepdim=True)], dim=-1)
        return _project_simplex(full)[..., :-1].clamp(min=low, max=high)


def _project_simplex(v: Tensor) -> Tensor:
    """Euclidean projection of (..., k) vectors onto the probability simplex (sort-based)."""
    k = v.shape[-1]
    u, _ = torch.sort(v, dim=-1, descending=True)
    css = u.cumsum(-1) - 1.0
    ind = torch.arange(1, k + 1, dtype=v.dtype, device=v.device)
    rho = ((u - css / ind) > 0).sum(-1, keepdim=True).clamp_min(1)
    tau = css.gather(-1, rho - 1) / rho.to(v.dtype)
    return (v - tau).clamp_min(0.0)


def _project_capped_sum(v: Tensor, low: Tensor, high: Tensor, total: float, iterations: int = 60) -> Tensor:
    """Euclidean projection of (..., d) vectors onto {low <= theta <= high, sum(theta) = total}.

    The projection is clamp(v - tau, low, high) for the shift tau that meets the sum. The sum falls
    monotonically in tau, so bisection finds which entries sit at a bound; tau then follows in
    closed form from the free entries (exact, and differentiable in v).
    """
    lo_tau = (v - high).amin(-1, keepdim=True)  # every entry at its upper bound: the sum is sum(high) >= total
    hi_tau = (v - low).amax(-1, keepdim=True)  # every entry at its lower bound: the sum is sum(low) <= total
    with torch.no_grad():
        for _ in range(iterations):  # 60 halvings shrink the bracket below float64 resolution
            tau = 0.5 * (lo_tau + hi_tau)
            over = torch.maximum(torch.minimum(v - tau, high), low).sum(-1, keepdim=True) > total
            lo_tau, hi_tau = torch.where(over, tau, lo_tau), torch.where(over, hi_tau, tau)
        shifted = v - 0.5 * (lo_tau + hi_tau)
        at_low, at_high = shifted <= low, shifted >= high
    free = ~(at_low | at_high)
    pinned = torch.where(at_low, low, torch.zeros_like(v)) + torch.where(at_high, high, torch.zeros_like(v))
    n_free = free.sum(-1, keepdim=True).clamp_min(1)
    tau = (torch.where(free, v, torch.zeros_like(v)).sum(-1, keepdim=True) - (total - pinned.sum(-1, keepdim=True))) / n_free
    return torch.maximum(torch.minimum(v - tau, high), low)


class TaskState(NamedTuple):
    """Physical state of a batch of episodes and the goal the task asks for."""

    x: Tensor  # (E, n) state
    phase: Tensor  # (E,) int64: index of the current goal (0 where the task has one goal), or steps done where goals follow a clock
    goal: Tensor  # (E, n) the current goal x_g (recorded as observation.goal)

    def repeat(self, k: int) -> TaskState:
        """Each episode's state k times (episode-major)."""
        return TaskState(*(v.repeat_interleave(k, 0) for v in self))


class HumanModel(NamedTuple):
    """The human's internal model as a mixture of LQ components."""

    lq: LQModel  # fields broadcast to (E, C, ...)
    log_weights: Tensor  # (E, C)


@dataclass(frozen=True)
class Task:
    """Base of all tasks; subclasses set the class variables and implement the hooks."""

    name: ClassVar[str]
    learners: ClassVar[tuple[str, ...]]
    default_learner: ClassVar[str]
    learner_defaults: ClassVar[dict[str, dict[str, float | str | tuple[float, ...]]]]
    n: ClassVar[int]  # state dimension
    m: ClassVar[int]  # command dimension
    conditions: ClassVar[tuple[str, ...]] = ("",)
    correction_choice: ClassVar[str] = "mix"
    """How the structured demo robot weighs correction_basis: "mix" (every term, U(-1, 1) each) or "one" (one term, U(0, 1))."""
    positive: ClassVar[tuple[str, ...]] = ()
    """Constants whose every entry must be > 0 (costs and responsiveness the human's Riccati equation needs)."""
    non_negative: ClassVar[tuple[str, ...]] = ()
    """Constants whose every entry must be >= 0 (state costs)."""
    free_length: ClassVar[tuple[str, ...]] = ()
    """List constants that may hold any number of entries; every other list keeps the shape of its default."""

    steps: int = 20
    """Steps per episode."""
    dt: float = 0.2
    """Seconds per step (sets the recorded fps)."""
    beta: float = 1.0
    """Rationality (inverse temperature) of the human's Boltzmann policy."""
    condition: str = ""
    """Variant of the task (e.g. the arm's defect axis)."""
    assist_scale: float = 0.5
    """Std of the robot's random correction during demos and for the Random baseline."""
    action_bound: float = 1.0
    """Bound of the robot's correction a (uR = uH + a) per command axis."""
    demo_theta0_spread: float = 0.0
    """Half-width of a uniform jitter of theta_0 across demos (0: one shared prior, as in the paper)."""
    demo_gain: float = 2.0
    """Largest factor k of the structured demo robot's scaling a = k uH (k = -2 cancels the command at alpha = 0.5)."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid constant and its valid range."""
        checks = [
            (self.steps >= 1, f"task.steps must be >= 1, got {self.steps}"),
            (MIN_DT <= self.dt <= MAX_DT, f"task.dt (the control step, s) must be in [{MIN_DT}, {MAX_DT}], got {self.dt}"),
            (self.beta > 0, f"task.beta must be > 0, got {self.beta}"),
            (self.assist_scale >= 0, f"task.assist_scale must be >= 0, got {self.assist_scale}"),
            (self.action_bound > 0, f"task.action_bound must be > 0, got {self.action_bound}"),
            (self.demo_theta0_spread >= 0, f"task.demo_theta0_spread must be >= 0, got {self.demo_theta0_spread}"),
            (self.demo_gain >= 0, f"task.demo_gain must be >= 0, got {self.demo_gain}"),
            (self.condition in self.conditions,
             f"task.condition must be one of {', '.join(repr(c) for c in self.conditions)}, got '{self.condition}'"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(f"{self.name}: {message}")
        self._check_constants()
        self._check_ranges()
        layout = self.layout
        for label, value in (("theta_star", self.theta_star), ("theta_0", self.theta_0)):
            if len(value) != layout.dim:
                raise UsageError(f"{self.name}: task.{label} needs {layout.dim} values ({', '.join(layout.names)}), got {len(value)}")
            outside = [n for n, v, lo, hi in zip(layout.names, value, layout.low, layout.high) if not lo <= v <= hi]
            if outside:
                raise UsageError(
                    f"{self.name}: task.{label} {list(value)} is outside the theta bounds for {', '.join(outside)} "
                    f"(low {list(layout.low)}, high {list(layout.high)})"
                )

    def _check_ranges(self) -> None:
        """Every ``<name>_low`` <= ``<name>_high`` entry by entry (a box starts are drawn from), every ``<name>_spread`` (a half-width) >= 0."""
        names = {f.name for f in dataclasses.fields(self)}
        for spread_name in sorted(n for n in names if n.endswith("_spread")):
            spread = torch.as_tensor(getattr(self, spread_name), dtype=torch.float64).reshape(-1)  # (k,)
            bad = [i for i in range(len(spread)) if not spread[i] >= 0]
            if bad:
                raise UsageError(f"{self.name}: task.{spread_name} is a half-width and must be >= 0 entry by entry; entry {bad[0]} is "
                                 f"{spread[bad[0]].item()}; fix: give its size without the sign")
        for low_name in sorted(n for n in names if n.endswith("_low") and n[:-4] + "_high" in names):
            high_name = low_name[:-4] + "_high"
            low = torch.as_tensor(getattr(self, low_name), dtype=torch.float64).reshape(-1)  # (k,)
            high = torch.as_tensor(getattr(self, high_name), dtype=torch.float64).reshape(-1)  # (k,)
            bad = [i for i in range(min(len(low), len(high))) if not low[i] <= high[i]]
            if bad:
                raise UsageError(f"{self.name}: task.{low_name} must be <= task.{high_name} entry by entry; entry {bad[0]} is "
                                 f"{low[bad[0]].item()} > {high[bad[0]].item()}; fix: swap or correct them")

    def _check_constants(self) -> None:
        """Every list constant has the shape of its default, and the ``positive`` ones are > 0."""
        for field in dataclasses.fields(self):
            value, default = getattr(self, field.name), field.default
            expected = _shape(default)
            if isinstance(default, tuple) and field.name not in self.free_length and expected and _shape(value) != expected:
                raise UsageError(f"{self.name}: task.{field.name} needs {_describe_shape(expected)}, got {_plain(value)}; "
                                 f"fix: e.g. --set task.{field.name}={_plain(default)} (the default)")
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for keys, bound, holds in ((self.positive, "> 0", lambda v: v > 0), (self.non_negative, ">= 0", lambda v: v >= 0)):
            for key in keys:
                value = getattr(self, key)
                if not all(holds(v) for v in (value if isinstance(value, tuple) else (value,))):
                    raise UsageError(f"{self.name}: task.{key} must be {bound} (every entry), got {_plain(value)}; "
                                     f"fix: e.g. --set task.{key}={_plain(defaults[key])} (the default)")

    # ---- layout and constants -------------------------------------------------------
    @property
    def layout(self) -> ThetaLayout:
        """Names and bounds of theta."""
        raise NotImplementedError

    @property
    def theta_star(self) -> Vector:
        """The true value the robot wants the human's theta to reach."""
        raise NotImplementedError

    @property
    def theta_0(self) -> Vector:
        """The human's initial theta in evaluation episodes."""
        raise NotImplementedError

    def theta_set(self) -> Tensor:
        """(K, d) candidate thetas for the Bayesian learner."""
        raise NotImplementedError(f"task {self.name} has no finite theta set")

    def theta_set_log_likelihood(self, state: TaskState, u: Tensor) -> Tensor:
        """(E, K) log P(u | x; theta_k) of commands u (E, m) under every theta of theta_set(): the Bayesian learner's evidence."""
        thetas = self.theta_set()
        K = thetas.shape[0]
        E = u.shape[0]
        states = state.repeat(K)
        return self.log_likelihood(thetas.repeat(E, 1), states, u.repeat_interleave(K, 0)).reshape(E, K)

    def frame_goal(self) -> Tensor:
        """(n,) the one goal of every episode, where the task has one (so a step in the goal's frame gives the state back)."""
        raise NotImplementedError(f"task {self.name} has no single goal")

    def executed_command(self, state: TaskState, x_next: Tensor) -> Tensor:
        """(E, m) the executed command that took the state to x_next, where the true dynamics give it back."""
        raise NotImplementedError(f"task {self.name}: the next state does not give the executed command back")

    def goal_relative_evidence(self, x_rel: Tensor, x_next_rel: Tensor) -> Tensor:
        """theta_set_log_likelihood of the executed command of a step given in the goal's frame (x - x_g, x' - x_g): (E, K)."""
        goal = self.frame_goal().expand_as(x_rel)
        state = TaskState(x_rel + goal, torch.zeros(x_rel.shape[0], dtype=torch.int64), goal)
        return self.theta_set_log_likelihood(state, self.executed_command(state, x_next_rel + goal))

    def prior_log_posterior(self, theta: Tensor) -> Tensor:
        """(E, K) the Bayesian learner's prior, as log-probabilities over theta_set(), for thetas (E, d)."""
        raise NotImplementedError(f"task {self.name} has no finite theta set")

    # ---- episodes -------------------------------------------------------------------
    def initial(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> tuple[TaskState, Tensor]:
        """Initial states and thetas (E, d); demos randomise the start state, evaluation uses a fixed one."""
        raise NotImplementedError

    def initial_theta(self, episodes: int, draws: Draws | torch.Generator, demo: bool) -> Tensor:
        """(E, d) theta_0 for every episode, jittered by demo_theta0_spread in demos."""
        theta = self.tensor(self.theta_0).expand(episodes, -1).clone()
        if demo and self.demo_theta0_spread > 0:
            s = self.demo_theta0_spread
            theta = self.layout.project(theta + uniform((-s,) * theta.shape[1], (s,) * theta.shape[1], episodes, draws))
        return theta

    def next_state(self, state: TaskState, u: Tensor) -> Tensor:
        """True (linear) physics: executed commands (E, m) -> x_{t+1} (E, n)."""
        raise NotImplementedError

    def advance(self, state: TaskState, x_next: Tensor) -> TaskState:
        """The state after a step that reached x_next: tasks with a goal sequence move on here."""
        return TaskState(x_next, state.phase, state.goal)

    def step(self, state: TaskState, u: Tensor) -> TaskState:
        """One step of the true task: physics, then the goal sequence."""
        return self.advance(state, self.next_state(state, u))

    # ---- the human ------------------------------------------------------------------
    def human_model(self, theta: Tensor, state: TaskState) -> HumanModel:
        """The human's internal model under theta (E, d) at the given state."""
        raise NotImplementedError

    def predict(self, theta: Tensor, state: TaskState, u: Tensor) -> Tensor:
        """The human's one-step prediction of x' for command u, under theta: (E, n)."""
        raise NotImplementedError(f"task {self.name}: theta does not enter the dynamics")

    def true_model(self, state: TaskState) -> LQModel:
        """The LQ model of the true dynamics and objective (for the optimal action u*)."""
        raise NotImplementedError

    # ---- the robot ------------------------------------------------------------------
    def robot_reward(self, theta: Tensor, state: TaskState, u: Tensor, u_h: Tensor) -> Tensor:
        """r_R for one step (E,): -||theta - theta*||^2 - ||u - uH||^2 (teaching; assistance tasks have their own)."""
        return -(theta - self.tensor(self.theta_star)).square().sum(-1) - (u - u_h).square().sum(-1)

    def task_cost(self, state: TaskState, u: Tensor) -> Tensor:
        """The task part of the robot's cost, under the true objective: (E,)."""
        raise NotImplementedError

    def correction_basis(self, state: TaskState, u_h: Tensor) -> Tensor:
        """(E, J, m) corrections that move theta, each at full strength; the structured demo robot weighs them.

        The default scales the command along each axis (a = k uH, |k| <= demo_gain): the executed
        u = (1 + alpha k) uH looks like a stronger or weaker actuator to the human.
        """
        return self.demo_gain * torch.diag_embed(u_h)  # (E, m, m)

    # ---- shared, derived from the hooks ---------------------------------------------
    def log_likelihood(self, theta: Tensor, state: TaskState, u: Tensor, scale: Tensor | None = None) -> Tensor:
        """log P(u | x; theta) of the human's (mixture) Boltzmann policy: (E,).

        ``scale`` (E,), where given, sets each command's rationality to beta * scale (a fitted
        model's confidence in its theta); None keeps the task's beta.
        """
        model = self.human_model(theta, state)
        x, u = state.x[:, None, :], u[:, None, :]
        if scale is None:
            logp = lq.boltzmann_log_likelihood(*model.lq, x, u, self.beta)  # (E, C)
        else:
            logp = lq.scaled_boltzmann_log_likelihood(*model.lq, x, u, self.beta, scale[:, None])  # (E, C)
        if logp.shape[-1] == 1:  # one component: logsumexp is the identity, and a reduction costs more than the likelihood
            return model.log_weights[:, 0] + logp[:, 0]
        return torch.logsumexp(model.log_weights + logp, dim=-1)

    def sample_action(self, theta: Tensor, state: TaskState, draws: Draws | torch.Generator) -> Tensor:
        """Draw the human's command uH ~ P(. | x; theta): (E, m)."""
        draws = Draws.of(draws)
        model = self.human_model(theta, state)
        sol = lq.solve(model.lq)
        E, C = model.log_weights.shape
        x = state.x[:, None, :].expand(-1, C, -1)
        u = lq.sample_action(model.lq, sol, x, self.beta, draws.normal(E, C, self.m))  # (E, C, m)
        if C == 1:
            return u[:, 0]
        pick = draws.categorical(model.log_weights.exp())  # (E,) the component acted on
        return u[torch.arange(E), pick]

    def optimal_action(self, state: TaskState) -> Tensor:
        """u* under the true dynamics and objective: (E, m)."""
        model = self.true_model(state)
        return lq.optimal_action(model, lq.solve(model), state.x)

    def tensor(self, values: Vector | tuple[Vector, ...]) -> Tensor:
        """A constant of this task as a float64 tensor."""
        return torch.tensor(values, dtype=DTYPE)

    def replace(self, **changes: Any) -> Task:
        """A copy with some constants changed."""
        return dataclasses.replace(self, **changes)


def _shape(value: Any) -> tuple[int, ...] | None:
    """(entries,) of a list of numbers, (rows, entries) of a list of lists; None when rows differ or mix."""
    if not isinstance(value, tuple):
        return ()
    widths = {len(v) if isinstance(v, tuple) else -1 for v in value}
    if not value or widths == {-1}:
        return (len(value),)
    return (len(value), widths.pop()) if len(widths) == 1 and -1 not in widths else None


def _describe_shape(shape: tuple[int, ...]) -> str:
    return f"{shape[0]} values" if len(shape) == 1 else f"{shape[0]} lists of {shape[1]} values"


def _plain(value: Any) -> str:
    """A constant as the JSON that --set reads."""
    return json.dumps(value).replace(" ", "")


def uniform(low: Vector, high: Vector, episodes: int, draws: Draws | torch.Generator) -> Tensor:
    """(E, len(low)) uniform draws in the box [low, high]."""
    lo, hi = torch.tensor(low, dtype=DTYPE), torch.tensor(high, dtype=DTYPE)
    return lo + (hi - lo) * Draws.of(draws).uniform(episodes, len(low))


def diag(values: Tensor) -> Tensor:
    """(..., k) -> (..., k, k) diagonal matrices."""
    return torch.diag_embed(values)


def quad(M: Tensor, v: Tensor) -> Tensor:
    """v' M v over the last dimension: (..., k) -> (...)."""
    return (v * (M @ v.unsqueeze(-1)).squeeze(-1)).sum(-1)
