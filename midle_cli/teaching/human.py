"""The robot's model of the human: how the person's theta moves and what they command, as the robot predicts them.

One protocol serves every place the robot reasons about the person, so each model is written once:
the teaching MDP (PPO trains against it), a trained policy's robot at evaluation (it tracks theta^
with it), and the model-predictive planner (it plans through it). A model keeps a state ``s`` of its
own and answers:

    theta(s)                        the predicted theta (E, d)
    act(s, x, draws), command(s, x) the person's sampled and mean command uH at state x
    update(s, step)                 s after the person saw a step the robot predicts (the human learns)
    observe(s, step)                s after a step the robot saw happen (where the model reads the person's command)
    sync(s, theta)                  s after the robot was shown the person's true theta (the Oracle alone reads it)

The kinds (``HUMANS``): ``fitted`` (f_phi, with the command filter where the model has one; in
the MDP an ensemble runs one member per episode), ``true`` (the simulated learner's own rule: the
Oracle), ``static`` (theta never moves: Static Assist).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, cast

import torch
from torch import Tensor

from midle_cli import lq
from midle_cli.draws import Draws
from midle_cli.errors import one_of
from midle_cli.learners import Learner, LearnerState
from midle_cli.model import FPhi, ModelEnsemble
from midle_cli.model.belief import Belief, CommandFilter, Motion
from midle_cli.tasks import Task, TaskState


class HumanModel(Protocol):
    """The human's learning dynamics and commands as the robot predicts them; ``s`` is the model's own state (module docstring).

    ``begin(theta0, draws)`` starts E episodes whose people start at theta0 (E, d) (a model that cannot know it ignores it);
    ``repeat(s, k)`` repeats each episode's state k times (episode-major), for a planner's sampled candidates.
    ``differentiable`` is False where a step has no usable derivative in the robot's action (``not_differentiable`` says why).
    """

    differentiable: bool
    not_differentiable: str

    def begin(self, theta0: Tensor, draws: Draws | None = None) -> Any: ...
    def theta(self, s: Any) -> Tensor: ...
    def act(self, s: Any, state: TaskState, draws: Draws) -> Tensor: ...
    def command(self, s: Any, state: TaskState) -> Tensor: ...
    def update(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any: ...
    def observe(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any: ...
    def heed(self, s: Any, state: TaskState, u_h: Tensor) -> Any: ...
    def expect(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any: ...
    def sync(self, s: Any, theta: Tensor) -> Any: ...
    def repeat(self, s: Any, k: int) -> Any: ...


def mean_command(task: Task, theta: Tensor, state: TaskState) -> Tensor:
    """E[uH | x; theta] of the task's (mixture) LQ Boltzmann human: (E, m)."""
    model = task.human_model(theta, state)
    u_star = lq.optimal_action(model.lq, lq.solve(model.lq), state.x[:, None, :])  # (E, C, m)
    return (torch.softmax(model.log_weights, dim=-1)[..., None] * u_star).sum(1)


class _Base:
    """What the models share: the LQ human commands under the model's theta, a step the robot observed is one the model
    predicts, and the true theta is not read."""

    differentiable = True
    not_differentiable = ""
    task: Task

    def theta(self, s: Any) -> Tensor:
        return s.theta

    def act(self, s: Any, state: TaskState, draws: Draws) -> Tensor:
        return self.task.sample_action(self.theta(s), state, draws)

    def command(self, s: Any, state: TaskState) -> Tensor:
        return mean_command(self.task, self.theta(s), state)

    def update(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any:
        return s

    def observe(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any:
        return self.update(s, state, u_h, u, next_state)

    def heed(self, s: Any, state: TaskState, u_h: Tensor) -> Any:
        return s  # only a filter reads the command ahead of the step's next state

    def expect(self, s: Any, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> Any:
        return self.observe(s, state, u_h, u, next_state)  # the state a step would leave, for a plan made ahead of it

    def sync(self, s: Any, theta: Tensor) -> Any:
        return s


class TrueModel(_Base):
    """The simulated learner's own rule (the Oracle's model); s is its LearnerState."""

    def __init__(self, task: Task, learner: Learner):
        self.task, self.learner = task, learner
        self.differentiable = learner.differentiable
        self.not_differentiable = f"the {learner.config.name} learner: {learner.not_differentiable}"

    def begin(self, theta0: Tensor, draws: Draws | None = None) -> LearnerState:
        return self.learner.init(theta0)

    def act(self, s: LearnerState, state: TaskState, draws: Draws) -> Tensor:
        return self.learner.act(s, state, draws)

    def command(self, s: LearnerState, state: TaskState) -> Tensor:
        mix = self.learner.mixture(s)  # a learner acting under a posterior over a finite theta set
        if mix is None:
            return mean_command(self.task, s.theta, state)
        thetas, log_w = mix  # (K, d), (E, K)
        E, K = log_w.shape
        u = mean_command(self.task, thetas.repeat(E, 1), state.repeat(K))  # (E * K, m)
        return (log_w.exp()[..., None] * u.reshape(E, K, -1)).sum(1)

    def update(self, s: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> LearnerState:
        return self.learner.update(s, state, u_h, u, next_state.x)

    def observe(self, s: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> LearnerState:
        # a learner whose state is theta alone is shown its theta before the robot acts again (sync): no replay needed
        return s if s.aux is None else self.update(s, state, u_h, u, next_state)

    def expect(self, s: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> LearnerState:
        return self.update(s, state, u_h, u, next_state)  # no sync comes before a plan made ahead of the step

    def sync(self, s: LearnerState, theta: Tensor) -> LearnerState:
        return self.learner.with_theta(s, theta)  # the family says what the truth replaces (a posterior is replayed instead)

    def repeat(self, s: LearnerState, k: int) -> LearnerState:
        return self.learner.repeat(s, k)


class FittedState(NamedTuple):
    """f_phi's estimate, its own state and, where the robot filters the person's commands, the estimate's covariance."""

    theta: Tensor  # (E, d)
    state: Any  # the form's state (an ensemble's: every member's)
    cov: Tensor | None = None  # (E, d, d); after a move through f_phi, still the one before it (motion)
    heeded: bool = False  # theta and cov already conditioned on this step's command (FittedModel.heed)
    motion: Motion | None = None  # the filter's last move, whose effect on cov is still to come


class FittedModel(_Base):
    """The fitted f_phi (Active Teach, Learning Assist); an ensemble answers as its members' mean.

    With a ``CommandFilter`` (a model fitted with a start per episode) every observed step also
    corrects the estimate by the person's command; predicted steps move by f_phi alone.
    """

    def __init__(self, task: Task, f_phi: FPhi, belief: CommandFilter | None = None):
        self.task, self.f_phi, self.belief = task, f_phi.eval(), belief
        for p in self.f_phi.parameters():
            p.requires_grad_(False)  # plans differentiate in the robot's actions, never in phi

    def begin(self, theta0: Tensor, draws: Draws | None = None) -> FittedState:
        if self.belief is not None:
            b = self.belief.begin(theta0.shape[0])
            return FittedState(b.theta, b.state, b.cov)
        with torch.no_grad():
            return FittedState(*self.f_phi.begin(theta0.shape[0]))

    def update(self, s: FittedState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> FittedState:
        features = self.f_phi.features(state.x, u_h, next_state.x, state.goal)
        return FittedState(*self.f_phi.advance(s.state, features))

    def observe(self, s: FittedState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> FittedState:
        if self.belief is None or s.cov is None:
            return self.update(s, state, u_h, u, next_state)
        s = self.heed(s, state, u_h)
        b = self.belief.move(Belief(s.theta, cast(Tensor, s.cov), s.state), state, u_h, next_state)
        return FittedState(b.theta, b.state, b.cov, motion=b.motion)

    def heed(self, s: FittedState, state: TaskState, u_h: Tensor) -> FittedState:
        """The filter's work that needs no x_{t+1}: the last move's spread of the covariance, then the update on the command
        uH_t at ``state``. A live server runs it after its reply to step t, so that step t+1 waits only for the move of
        theta^ through f_phi; observe does it where it was not done."""
        if self.belief is None or s.cov is None or s.heeded:
            return s
        b = self.belief.condition(Belief(s.theta, s.cov, s.state, s.motion), state, u_h)
        return FittedState(b.theta, b.state, b.cov, heeded=True)

    def repeat(self, s: FittedState, k: int) -> FittedState:
        cov = None if s.cov is None else s.cov.repeat_interleave(k, 0)
        motion = None if s.motion is None else s.motion.repeat(k)
        return FittedState(s.theta.repeat_interleave(k, 0), self.f_phi.repeat_state(s.state, k), cov, s.heeded, motion)


class MemberState(NamedTuple):
    """theta (E, d), the member running each episode (E,) and each member's state (None where it runs none)."""

    theta: Tensor
    member: Tensor
    states: list[Any]


class MemberModel(_Base):
    """An ensemble f_phi in the teaching MDP: each episode is run by one member drawn for it, so the robot trains against
    each plausible model in turn."""

    def __init__(self, task: Task, ensemble: ModelEnsemble):
        self.task, self.ensemble = task, ensemble.eval()

    def begin(self, theta0: Tensor, draws: Draws | None = None) -> MemberState:
        if draws is None:
            raise ValueError("an ensemble's episodes draw their member: begin needs the episodes' draws")
        member = draw_members(draws, theta0.shape[0], self.ensemble.size)
        with torch.no_grad():
            theta, states = self.ensemble.begin_members(member)
        return MemberState(theta, member, states)

    def update(self, s: MemberState, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> MemberState:
        features = self.ensemble.features(state.x, u_h, next_state.x, state.goal)
        theta, states = self.ensemble.advance_members(s.member, s.states, features)
        return MemberState(theta, s.member, states)

    def repeat(self, s: MemberState, k: int) -> MemberState:
        raise ValueError("an ensemble's members run whole episodes; plan through the ensemble's mean (a fitted model) instead")


def draw_members(draws: Draws, rows: int, k: int) -> Tensor:
    """The ensemble member that runs each new episode (rows,), uniform over the K members, from the episodes' own streams."""
    return (draws.uniform(rows, 1)[:, 0] * k).long().clamp_max(k - 1)


class StaticModel(_Base):
    """A human who never learns (Static Assist's model); s is theta (E, d), the population's theta_0 for ever."""

    def __init__(self, task: Task):
        self.task = task

    def begin(self, theta0: Tensor, draws: Draws | None = None) -> Tensor:
        # the robot has not seen this person before: it believes the task's theta_0, whatever theta_0 the person holds
        return self.task.tensor(self.task.theta_0).to(theta0.dtype).expand(theta0.shape[0], -1).clone()  # (E, d)

    def theta(self, s: Tensor) -> Tensor:
        return s

    def repeat(self, s: Tensor, k: int) -> Tensor:
        return s.repeat_interleave(k, 0)


class Tracking:
    """A robot that follows the person through its model of the human, ``human`` in state ``s``: every observed step moves
    the state (no gradients flow), and its belief is the estimate of theta it last acted on."""

    human: HumanModel
    s: Any
    _belief: Tensor | None

    def observe(self, state: TaskState, u_h: Tensor, u: Tensor, next_state: TaskState) -> None:
        with torch.no_grad():
            self.s = self.human.observe(self.s, state, u_h, u, next_state)

    def heed(self, state: TaskState, u_h: Tensor, u: Tensor) -> None:
        """The part of the next observe that needs only the step just answered, its command uH_t and the executed u
        (rollout.Robot)."""
        with torch.no_grad():
            self.s = self.human.heed(self.s, state, u_h)

    def belief(self) -> Tensor | None:
        return self._belief


FITTED, TRUE, STATIC = "fitted", "true", "static"
HUMANS = (FITTED, TRUE, STATIC)
"""The kinds of the robot's model of the human, as a baseline names its own (teaching/baselines.py)."""
FILTER, RECURRENCE = "filter", "model"
BELIEFS = (FILTER, RECURRENCE)
"""teach.belief: how a fitted model's estimate follows a person at run time: the command filter through f_phi (where the
model has one), or f_phi's own recurrence from its fitted start."""


def check_belief(belief: str) -> None:
    """A UsageError unless teach.belief names one of BELIEFS."""
    one_of("teach.belief", belief, BELIEFS, "--set teach.belief=filter")


def filters(belief: str | None) -> bool:
    """Whether a policy whose teach.belief is ``belief`` runs the command filter (policies made before the setting: yes, its default)."""
    return belief in (None, FILTER)


def human_model(kind: str, task: Task, *, f_phi: FPhi | None = None, learner: Learner | None = None,
                belief: CommandFilter | None = None, members: bool = False) -> HumanModel:
    """The robot's model of the human of ``kind``: f_phi (with its command filter), the true learner, or a static theta.

    ``members``: an ensemble f_phi runs one member per episode (the teaching MDP), not their mean.
    """
    if kind == FITTED:
        if f_phi is None:
            raise ValueError("the fitted model of the human needs f_phi")
        if members and f_phi.size > 1:
            return MemberModel(task, cast(ModelEnsemble, f_phi))
        return FittedModel(task, f_phi, belief)
    if kind == TRUE:
        if learner is None:
            raise ValueError("the true model of the human needs the simulated learner")
        return TrueModel(task, learner)
    if kind == STATIC:
        return StaticModel(task)
    raise ValueError(f"the robot's model of the human is one of {', '.join(HUMANS)}, got {kind!r}")
