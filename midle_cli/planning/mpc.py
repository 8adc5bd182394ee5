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
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import torch
from torch import Tensor

from midle_cli import lq
from midle_cli.errors import UsageError
from midle_cli.learners import Learner, LearnerState
from midle_cli.model import FPhi, KVCache
from midle_cli.model.belief import Belief, CommandFilter
from midle_cli.tasks import Task, TaskState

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

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid setting, its valid range and a fix."""
        if self.method not in METHODS:
            raise UsageError(f"teach.mpc.method must be one of {', '.join(METHODS)}, got '{self.method}'; fix: --set teach.mpc.method=adam")
        for key, low in (("horizon", 0), ("iterations", 1), ("samples", 2), ("elites", 2), ("seed", 0)):
            if getattr(self, key) < low:
                raise UsageError(f"teach.mpc.{key} must be >= {low}, got {getattr(self, key)}; "
                                 f"fix: --set teach.mpc.{key}={getattr(PlannerSettings(), key)} (the default)")
        if self.elites > self.samples:
            raise UsageError(f"teach.mpc.elites ({self.elites}) must be <= teach.mpc.samples ({self.samples}); fix: --set teach.mpc.elites=8")
        for key, ok, rng in (("step_size", self.step_size > 0, "> 0"), ("effort_weight", self.effort_weight >= 0, ">= 0"),
                             ("discount", 0 < self.discount <= 1, "in (0, 1]")):
            if not ok:
                raise UsageError(f"teach.mpc.{key} must be {rng}, got {getattr(self, key)}; "
                                 f"fix: --set teach.mpc.{key}={getattr(PlannerSettings(), key)} (the default)")


class LearningModel(Protocol):
    """The human's learning dynamics as the robot predicts them; ``s`` is the model's own state."""

    def theta(self, s: Any) -> Tensor:
        """The predicted theta (E, d) in state s."""
        ...

    def command(self, s: Any, state: TaskState) -> Tensor:
        """The human's mean command (E, m) at ``state`` in state s."""
        ...

    def update(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any:
        """s after the human saw one step."""
        ...

    def observe(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any:
        """s after a step the robot observed (a predicted step is ``update``'s): where the model reads the person's commands."""
        ...

    def repeat(self, s: Any, k: int) -> Any:
        """Each episode's state repeated k times (episode-major), for sampled candidates."""
        ...


def mean_command(task: Task, theta: Tensor, state: TaskState) -> Tensor:
    """E[uH | x; theta] of the task's (mixture) LQ Boltzmann human: (E, m)."""
    model = task.human_model(theta, state)
    u_star = lq.optimal_action(model.lq, lq.solve(model.lq), state.x[:, None, :])  # (E, C, m)
    return (torch.softmax(model.log_weights, dim=-1)[..., None] * u_star).sum(1)


def _repeat_state(state: TaskState, k: int) -> TaskState:
    return TaskState(*(v.repeat_interleave(k, 0) for v in state))


class TrueLearning:
    """The true learner's own rule (the Oracle's model); s is a LearnerState."""

    def __init__(self, task: Task, learner: Learner):
        self.task, self.learner = task, learner
        self.differentiable = learner.differentiable
        """False where the learner's step has no usable derivative in the robot's action (e.g. it differentiates the DARE)."""
        self.not_differentiable = f"the {learner.config.name} learner: {learner.not_differentiable}"

    def theta(self, s: LearnerState) -> Tensor:
        return s.theta

    def command(self, s: LearnerState, state: TaskState) -> Tensor:
        mix = self.learner.mixture(s)
        if mix is None:
            return mean_command(self.task, s.theta, state)
        thetas, log_w = mix  # (K, d), (E, K)
        E, K = log_w.shape
        u = mean_command(self.task, thetas.repeat(E, 1), _repeat_state(state, K))  # (E * K, m)
        return (log_w.exp()[..., None] * u.reshape(E, K, -1)).sum(1)

    def update(self, s: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> LearnerState:
        return self.learner.update(s, state, u_h, u, next_state.x)

    def observe(self, s: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> LearnerState:
        return self.update(s, state, u_h, u, next_state)

    def repeat(self, s: LearnerState, k: int) -> LearnerState:
        return self.learner.repeat(s, k)


class FittedState(NamedTuple):
    """f_phi's estimate, its key/value cache and, where the robot filters the person's commands, the estimate's covariance."""

    theta: Tensor  # (E, d)
    cache: KVCache
    cov: Tensor | None = None  # (E, d, d)


class FittedLearning:
    """The fitted learning-dynamics model f_phi (Active Teach, Learning Assist).

    With a ``CommandFilter`` (a model fitted with a start per episode) every observed step also
    corrects the estimate by the person's command; planned steps move by f_phi alone.
    """

    def __init__(self, task: Task, model: FPhi, belief: CommandFilter | None = None):
        self.task, self.model, self.belief = task, model.eval(), belief
        for p in self.model.parameters():
            p.requires_grad_(False)  # plans differentiate in the robot's actions, never in phi

    def begin(self, episodes: int) -> FittedState:
        """f_phi's prior estimate theta_0 for a batch of new episodes."""
        if self.belief is not None:
            return FittedState(*_from_belief(self.belief.begin(episodes)))
        with torch.no_grad():
            return FittedState(*self.model.begin(episodes))

    def observe(self, s: FittedState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> FittedState:
        if self.belief is None or s.cov is None:
            return self.update(s, state, u_h, u, next_state)
        return FittedState(*_from_belief(self.belief.observe(Belief(s.theta, s.cov, s.cache), state, u_h, next_state)))

    def theta(self, s: FittedState) -> Tensor:
        return s.theta

    def command(self, s: FittedState, state: TaskState) -> Tensor:
        return mean_command(self.task, s.theta, state)

    def update(self, s: FittedState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> FittedState:
        features = self.model.features(state.x, u_h, next_state.x, state.goal)
        return FittedState(*self.model.advance(s.cache, features))

    def repeat(self, s: FittedState, k: int) -> FittedState:
        cache = KVCache([v.repeat_interleave(k, 0) for v in s.cache.keys], [v.repeat_interleave(k, 0) for v in s.cache.values])
        return FittedState(s.theta.repeat_interleave(k, 0), cache)


def _from_belief(b: Belief) -> tuple[Tensor, KVCache, Tensor]:
    return b.theta, b.cache, b.cov


class StaticLearning:
    """A human who never learns (Static Assist's model); s is theta (E, d)."""

    def __init__(self, task: Task):
        self.task = task

    def theta(self, s: Tensor) -> Tensor:
        return s

    def command(self, s: Tensor, state: TaskState) -> Tensor:
        return mean_command(self.task, s, state)

    def update(self, s: Tensor, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Tensor:
        return s

    def observe(self, s: Tensor, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Tensor:
        return s

    def repeat(self, s: Tensor, k: int) -> Tensor:
        return s.repeat_interleave(k, 0)


class Planner:
    """Receding-horizon optimisation of a batch of episodes' corrections."""

    def __init__(self, task: Task, model: LearningModel, settings: PlannerSettings, alpha: float):
        if settings.method == "adam" and not getattr(model, "differentiable", True):
            raise UsageError(f"teach.mpc.method=adam cannot plan through {getattr(model, 'not_differentiable', 'this model')}; "
                             "fix: --set teach.mpc.method=cem")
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

    def plan(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor) -> Tensor:
        """The best plan found (E, H, m) in [-1, 1], starting the search from ``start`` (E, H, m)."""
        if self.settings.method == "cem":
            return self._cem(s, state, u_h, start)
        return self._adam(s, state, u_h, start)

    def _adam(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor) -> Tensor:
        z = start.clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=self.settings.step_size)
        best, best_j = start.clone(), torch.full((start.shape[0],), -torch.inf, dtype=torch.float64)
        for _ in range(self.settings.iterations + 1):
            with torch.enable_grad():
                j = self.predicted_return(s, state, u_h, z)
            better = j.detach() > best_j  # keep each episode's best iterate: Adam may overshoot
            best = torch.where(better[:, None, None], z.detach(), best)
            best_j = torch.where(better, j.detach(), best_j)
            opt.zero_grad()
            (-j.sum()).backward()
            opt.step()
            with torch.no_grad():
                z.clamp_(-1.0, 1.0)
        return best

    def _cem(self, s: Any, state: TaskState, u_h: Tensor, start: Tensor) -> Tensor:
        cfg = self.settings
        E, H, m = start.shape
        N = cfg.samples
        s_n, state_n, u_h_n = self.model.repeat(s, N), _repeat_state(state, N), u_h.repeat_interleave(N, 0)
        mean, std = start.clone(), torch.full_like(start, 0.5)
        best, best_j = start.clone(), torch.full((E,), -torch.inf, dtype=torch.float64)
        for _ in range(cfg.iterations):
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
            best = torch.where(improve[:, None, None], elite[:, 0], best)
            best_j = torch.where(improve, top_j, best_j)
        return best


class PlanningRobot:
    """A robot that re-plans its correction every step (the Robot interface of the rollout).

    ``tracker`` keeps the model state the plan starts from: the true learner (oracle, fed the
    true theta; a belief is replayed from the observed steps), f_phi fed the observed steps, or
    the prior theta_0 (static-assist). ``plan_seconds`` holds each step's planning time.
    """

    def __init__(self, planner: Planner, start: Any, true_theta: bool):
        self.planner, self.s, self.true_theta = planner, start, true_theta
        self.plan_seconds: list[float] = []
        self._z: Tensor | None = None
        self._belief: Tensor | None = None

    def act(self, t: int, state: TaskState, u_h: Tensor, theta: Tensor) -> Tensor:
        task, cfg = self.planner.task, self.planner.settings
        if self.true_theta and isinstance(self.planner.model, TrueLearning):
            self.s = self.planner.model.learner.with_theta(self.s, theta)  # the oracle reads the human's true theta
        self._belief = self.planner.model.theta(self.s).detach().to(torch.float64)
        if cfg.horizon == 0:
            self.plan_seconds.append(0.0)
            return torch.zeros_like(u_h)
        began = time.perf_counter()
        start = self._start(u_h.shape[0], task.m)
        self._z = self.planner.plan(self.s, state, u_h, start)
        self.plan_seconds.append(time.perf_counter() - began)
        return task.action_bound * self._z[:, 0].to(torch.float64)

    def _start(self, episodes: int, m: int) -> Tensor:
        H = self.planner.settings.horizon
        if self._z is None or not self.planner.settings.warm_start:
            return torch.zeros(episodes, H, m, dtype=torch.float64)
        return torch.cat([self._z[:, 1:], torch.zeros_like(self._z[:, :1])], dim=1)  # shifted by the step taken

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        with torch.no_grad():
            self.s = self.planner.model.observe(self.s, state, u_h, u, next_state)

    def belief(self) -> Tensor | None:
        return self._belief
