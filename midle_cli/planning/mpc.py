"""Model-predictive teaching: plan the robot's corrections through the human's learning dynamics.

At every step the robot optimises its next H corrections a_0 .. a_{H-1} (E, H, m), each in
[-action_bound, action_bound], for the predicted return

    J(a) = sum_k gamma^k r_R(theta_{k+1}, x_{k+1}, u_k, uH_k),   u_k = uH_k + alpha a_k,
    x_{k+1} = f(x_k, u_k)                  (the task's physics, known to the robot)
    theta_{k+1} = f_L(theta_k, x_k, uH_k, u_k, x_{k+1})   (the true learner: oracle)
                = f_phi(history, x_k, uH_k, x_{k+1})      (the fitted model: active-teach, learning-assist)
                = theta_k                                 (static-assist)
    uH_{k+1} = E[uH | x_{k+1}; theta_{k+1}]               (the LQ Boltzmann human's mean command)

with uH_0 the command the human has just given; it executes a_0 and plans again (receding
horizon). The effort part ||u - uH||^2 of r_R is weighted by ``effort_weight``. Two optimisers:
``adam`` takes gradient steps on J through the learner and the LQ human (the DARE's adjoint
gives d u*/d theta), ``cem`` (cross-entropy method) needs forward passes alone, so it also
serves learners whose step itself differentiates the DARE (``likelihood``), whose derivative
in the robot's action would need the DARE's second derivative. Every episode of the batch is
planned at once; episodes never mix, so a batch plans as each episode would alone.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from midle_cli.errors import UsageError, one_of, require
from midle_cli.identity import counts
from midle_cli.tasks import Task, TaskState
from midle_cli.teaching.human import HumanModel, Tracking

METHODS = ("adam", "cem")


@dataclass(frozen=True)
class PlannerSettings:
    """How the robot plans (the `teach.mpc.*` settings)."""

    horizon: int = 10
    """Corrections planned ahead H (0: never intervene)."""
    iterations: int = 30
    """Optimiser iterations per step (Adam steps or CEM generations)."""
    method: str = "adam"
    """adam (gradient steps through the human model) or cem (sampling, no gradients)."""
    step_size: float = 0.1
    """Adam step size, in units of the correction bound."""
    samples: int = 64
    """cem: candidate plans per episode and generation."""
    elites: int = 8
    """cem: best candidates the next generation is fitted to."""
    effort_weight: float = 1.0
    """Weight of the effort term ||u - uH||^2 in the planned return (1: the task's own robot reward)."""
    discount: float = 1.0
    """gamma of the planned return."""
    warm_start: bool = True
    """Start each step's optimisation from the previous plan, shifted by one step."""
    seed: int = 0
    """Seed of cem's sampling."""
    warm_iterations: int = field(default=0, metadata=counts(lambda c: c.warm_iterations != 0))
    """Iterations of a step that starts from the previous plan (0: as many as iterations); an episode's first step runs iterations."""
    tolerance: float = field(default=0.0, metadata=counts(lambda c: c.tolerance != 0.0))
    """Stop a step's search once an iteration raises no episode's best return by more than this share of it (0: never stop early)."""
    ahead: bool = field(default=False, metadata=counts(lambda c: c.ahead))
    """Search for the next step's plan between steps, from the state the last correction predicts and the model's mean command
    there; the step itself then scores the plans that search visited at the state and command it brings, and keeps the best."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid setting, its valid range and a fix."""
        one_of("teach.mpc.method", self.method, METHODS, "--set teach.mpc.method=adam")
        for key, low in (("horizon", 0), ("iterations", 1), ("samples", 2), ("elites", 2), ("seed", 0), ("warm_iterations", 0)):
            require(getattr(self, key) >= low, f"teach.mpc.{key}", f">= {low}", getattr(self, key),
                    f"--set teach.mpc.{key}={getattr(PlannerSettings(), key)} (the default)")
        if self.elites > self.samples:
            raise UsageError(f"teach.mpc.elites ({self.elites}) must be <= teach.mpc.samples ({self.samples}); "
                             f"fix: --set teach.mpc.elites={PlannerSettings().elites}")
        for key, ok, rng in (("step_size", self.step_size > 0, "> 0"), ("effort_weight", self.effort_weight >= 0, ">= 0"),
                             ("discount", 0 < self.discount <= 1, "in (0, 1]"),
                             ("tolerance", 0 <= self.tolerance < 1, "in [0, 1)")):
            require(ok, f"teach.mpc.{key}", rng, getattr(self, key),
                    f"--set teach.mpc.{key}={getattr(PlannerSettings(), key)} (the default)")


class Planner:
    """Receding-horizon optimisation of a batch of episodes' corrections."""

    def __init__(self, task: Task, model: HumanModel, settings: PlannerSettings, alpha: float):
        if settings.method == "adam" and not model.differentiable:
            raise UsageError(f"teach.mpc.method=adam cannot plan through {model.not_differentiable}; fix: --set teach.mpc.method=cem")
        self.task, self.model, self.settings, self.alpha = task, model, settings, alpha
        self.generator = torch.Generator().manual_seed(settings.seed)

    def predicted_return(self, s: Any, state: TaskState, u_h: Tensor, z: Tensor) -> Tensor:
        """J of normalised plans z (E, H, m) in [-1, 1] from model state s, the state and uH_0: (E,)."""
        task, cfg = self.task, self.settings
        total = torch.zeros(z.shape[0], dtype=torch.float64)
        for k in range(z.shape[1]):
            a = task.action_bound * z[:, k].to(torch.float64)
            u = u_h + self.alpha * a
            next_state = task.advance(state, task.next_state(state, u))
            s = self.model.update(s, state, u_h, u, next_state)
            theta = self.model.theta(s).to(torch.float64)
            scored = TaskState(next_state.x, state.phase, state.goal)  # x' against the step's own goal, as evaluate scores it
            r = task.robot_reward(theta, scored, u, u_h) + (1.0 - cfg.effort_weight) * (u - u_h).square().sum(-1)
            total = total + cfg.discount**k * r
            state = next_state
            if k + 1 < z.shape[1]:
                u_h = self.model.command(s, state)
        return total

    def plan(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor, iterations: int | None = None) -> Tensor:
        """The best plan found (E, H, m) in [-1, 1], starting the search from ``start`` (E, H, m), in ``iterations`` (default: the settings')."""
        iterations = self.settings.iterations if iterations is None else iterations
        if self.settings.method == "cem":
            return self._cem(s, state, u_h, start, iterations)
        return self._adam(s, state, u_h, start, iterations)

    def search(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor, iterations: int) -> Tensor:
        """The plans a search from ``start`` visits (E, K, H, m), ``start`` first, none of them scored after its last step:
        Adam's iterates, or cem's start and best (for ``choose``, which scores them where the plans will run)."""
        if self.settings.method == "cem":
            return torch.stack([start, self._cem(s, state, u_h, start, iterations)], dim=1)
        return torch.stack([z for z, _ in self._iterates(s, state, u_h, start, iterations)], dim=1)

    def _iterates(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor,
                  iterations: int) -> Iterator[tuple[Tensor, Tensor | None]]:
        """Adam's iterates from ``start`` with their returns J (E,), each computed with the gradient the next step follows; the
        last iterate is never stepped from, so it comes unscored (None)."""
        z = start.clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=self.settings.step_size)
        for _ in range(iterations):
            with torch.enable_grad():  # a caller's no_grad would leave nothing to step along
                j = self.predicted_return(s, state, u_h, z)
                loss = -j.sum()
            yield z.detach().clone(), j.detach()
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                z.clamp_(-1.0, 1.0)
        yield z.detach().clone(), None

    def choose(self, s: Any, state: TaskState, u_h: Tensor, plans: Tensor) -> Tensor:
        """Each episode's best (E, H, m) of its K candidate plans ``plans`` (E, K, H, m) from model state s, the state and uH_0."""
        E, K = plans.shape[:2]
        with torch.no_grad():
            j = self.predicted_return(self.model.repeat(s, K), state.repeat(K), u_h.repeat_interleave(K, 0), plans.flatten(0, 1))
        return plans[torch.arange(E), j.reshape(E, K).argmax(1)]  # a tie keeps the first candidate

    def _settled(self, gain: Tensor, best_j: Tensor) -> bool:
        """Whether an iteration that raised each episode's best return by ``gain`` (E,) leaves every plan settled (teach.mpc.tolerance)."""
        return self.settings.tolerance > 0 and bool((gain <= self.settings.tolerance * best_j.abs()).all())

    def _adam(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor, iterations: int) -> Tensor:
        best, best_j = start.clone(), torch.full((start.shape[0],), -torch.inf, dtype=torch.float64)
        for i, (z, j) in enumerate(self._iterates(s, state, u_h, start, iterations)):
            if j is None:  # the last iterate, scored without a graph
                with torch.no_grad():
                    j = self.predicted_return(s, state, u_h, z)
            better = j > best_j  # keep each episode's best iterate: Adam may overshoot
            gain = torch.where(better, j - best_j, torch.zeros_like(best_j))
            best, best_j = torch.where(better[:, None, None], z, best), torch.where(better, j, best_j)
            if i > 0 and self._settled(gain, best_j):
                break
        return best

    def _cem(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor, iterations: int) -> Tensor:
        cfg = self.settings
        E, H, m = start.shape
        N = cfg.samples
        s_n, state_n, u_h_n = self.model.repeat(s, N), state.repeat(N), u_h.repeat_interleave(N, 0)
        mean, std = start.clone(), torch.full_like(start, 0.5)
        best, best_j = start.clone(), torch.full((E,), -torch.inf, dtype=torch.float64)
        for i in range(iterations):
            noise = torch.randn(E, N, H, m, generator=self.generator, dtype=start.dtype)
            z = (mean[:, None] + std[:, None] * noise).clamp(-1.0, 1.0)
            z[:, 0] = mean  # the current mean is always a candidate
            with torch.no_grad():
                j = self.predicted_return(s_n, state_n, u_h_n, z.reshape(E * N, H, m)).reshape(E, N)
            top = j.topk(cfg.elites, dim=1).indices  # (E, elites)
            elite = z.gather(1, top[..., None, None].expand(-1, -1, H, m))
            mean, std = elite.mean(1), elite.std(1) + 1e-3
            top_j = j.gather(1, top[:, :1])[:, 0]
            improve = top_j > best_j
            gain = torch.where(improve, top_j - best_j, torch.zeros_like(best_j))
            best = torch.where(improve[:, None, None], elite[:, 0], best)
            best_j = torch.where(improve, top_j, best_j)
            if i > 0 and self._settled(gain, best_j):
                break
        return best


class PlanningRobot(Tracking):
    """A robot that re-plans its correction every step (the Robot interface of the rollout).

    ``start`` is its model of the human's state for the batch (teaching/human.py): the true learner
    (the Oracle, shown the true theta before each plan), f_phi fed the observed steps, or the prior
    theta_0 (Static Assist). ``plan_seconds`` holds each step's planning time, a search run ahead of
    the step (teach.mpc.ahead) included. A search ahead runs in ``heed``, which a live server calls
    between steps and ``observe`` calls otherwise, so both run the same plans.
    """

    def __init__(self, planner: Planner, start: Any):
        self.planner, self.human, self.s = planner, planner.model, start
        self.plan_seconds: list[float] = []
        self._z: Tensor | None = None
        self._belief: Tensor | None = None
        self._due = False  # the plan just made awaits the search ahead for the next step
        self._ahead: Tensor | None = None  # the plans (E, K, H, m) a search ahead visited for the coming step

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        task, cfg, model = self.planner.task, self.planner.settings, self.planner.model
        self.s = model.sync(self.s, theta)  # only the Oracle's model reads the true theta
        self._belief = model.theta(self.s).detach().to(torch.float64)
        if cfg.horizon == 0:
            self.plan_seconds.append(0.0)
            return torch.zeros_like(u_h)
        began = time.perf_counter()
        if self._ahead is None and self._z is None:
            self.prepare(state)  # as a live session whose hello gave the start does before its first step
        if self._ahead is not None:
            self._z = self.planner.choose(self.s, state, u_h, self._ahead)
        else:
            start = self._start(u_h.shape[0], task.m)
            self._z = self.planner.plan(self.s, state, u_h, start, self._iterations())
        self.plan_seconds.append(time.perf_counter() - began)
        self._ahead, self._due = None, True
        return task.action_bound * self._z[:, 0].to(torch.float64)

    def prepare(self, state: TaskState) -> None:
        """(teach.mpc.ahead) The search for an episode's first plan, from a zero plan at its start ``state`` and the command the
        model expects there, before the first step brings the person's own. A robot that does not search ahead plans at the step."""
        if not self.planner.settings.ahead or self.planner.settings.horizon == 0:
            return
        with torch.no_grad():
            u_h = self.human.command(self.s, state)
        self._ahead = self.planner.search(self.s, state, u_h, self._start(u_h.shape[0], self.planner.task.m), self._iterations())

    def heed(self, state: TaskState, u_h: Tensor, u: Tensor) -> None:
        """The model's work on the command uH_t, then (teach.mpc.ahead) the search for step t+1's plan from the executed u."""
        super().heed(state, u_h, u)
        if self._due and self.planner.settings.ahead:
            began = time.perf_counter()
            self._ahead = self._search_ahead(state, u_h, u)
            self.plan_seconds[-1] += time.perf_counter() - began
        self._due = False

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        self.heed(state, u_h, u)  # what a live server does between steps, before x_{t+1} is known
        super().observe(state, u_h, u, next_state)

    def _search_ahead(self, state: TaskState, u_h: Tensor, u: Tensor) -> Tensor:
        """The plans a search from the shifted plan visits at the next state u predicts and the command expected there."""
        planner, task, model = self.planner, self.planner.task, self.planner.model
        with torch.no_grad():
            guess = task.advance(state, task.next_state(state, u))
            s = model.expect(self.s, state, u_h, u, guess)
            u_next = model.command(s, guess)
        return planner.search(s, guess, u_next, self._start(u_h.shape[0], task.m), self._iterations())

    def _iterations(self) -> int:
        """The search's iterations: warm_iterations from a plan shifted from the last one (near its optimum already), else all."""
        cfg = self.planner.settings
        return cfg.warm_iterations if self._z is not None and cfg.warm_start and cfg.warm_iterations > 0 else cfg.iterations

    def _start(self, episodes: int, m: int) -> Tensor:
        H = self.planner.settings.horizon
        if self._z is None or not self.planner.settings.warm_start:
            return torch.zeros(episodes, H, m, dtype=torch.float64)
        return torch.cat([self._z[:, 1:], torch.zeros_like(self._z[:, :1])], dim=1)  # shifted by the step taken
