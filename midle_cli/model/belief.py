"""The robot's online belief about one person's theta: f_phi's recurrence, corrected by that person's commands.

A recurrent f_phi fitted with a start per training episode (``fit.start = "episode"``) knows how
theta moves and how widely people's starts spread (``start_std``, per entry). A new person's
start is unknown, so the robot treats theta_t as the state of an extended Kalman filter whose
motion is f_phi and whose measurement is the human's command, uH_t ~ N(u*(theta_t), H_t^-1)
with H_t = 2 beta (R + B'PB) (the LQ Boltzmann human, one component):

    update   J = d u*/d theta at theta^_t,   G = Sigma_t J' (H_t^-1 + J Sigma_t J')^-1
             theta+ = theta^_t + G (uH_t - u*(theta^_t))  (clipped into the bounds),   Sigma+ = (I - G J) Sigma_t
    predict  theta^_{t+1} = f_phi(theta+, step_t),   Sigma_{t+1} = F Sigma+ F',   F = d f_phi / d theta at theta+

starting from theta^_0 = f_phi's start and Sigma_0 = diag(start_std^2). f_phi's rule is
deterministic, so the only uncertainty carried is the start's: as commands accumulate Sigma
shrinks and the belief settles on f_phi's own recurrence from this person's start. H_t is held
fixed within the update (its change with theta is O(1) against J'HJ's O(beta)); iterating the
update (Gauss-Newton on the posterior) changed the arm's tracking error by under 0.002. Where
f_phi holds an entry at its bound, F's row is the identity rather than the clip's 0, so the
entry keeps its variance and later commands can still move it.
"""

from __future__ import annotations

import math
from typing import NamedTuple, cast

import torch
from torch import Tensor

from midle_cli import lq
from midle_cli.errors import ArtifactError
from midle_cli.model.forms import RecurrentForm, form_of
from midle_cli.model.forms.rule import EDGE, RuleState
from midle_cli.model.fphi import FPhi
from midle_cli.model.sequences import Sequences
from midle_cli.tasks import Task, TaskState


class Motion(NamedTuple):
    """A move through f_phi whose effect on the covariance is still to come (CommandFilter.spread)."""

    theta: Tensor  # theta+ (E, d), where the move began
    state: RuleState  # f_phi's state there
    features: Tensor  # the step's features (E, f)

    def repeat(self, k: int) -> Motion:
        """Each episode's move repeated k times (episode-major)."""
        return Motion(self.theta.repeat_interleave(k, 0), self.state.repeat(k), self.features.repeat_interleave(k, 0))


class Belief(NamedTuple):
    """theta^_t (E, d), its covariance Sigma_t (E, d, d) and f_phi's own state (z_t).

    After ``move`` the covariance is still the one before the move (Sigma+), and ``motion`` holds what ``spread`` needs.
    """

    theta: Tensor
    cov: Tensor
    state: RuleState
    motion: Motion | None = None


class CommandFilter:
    """Track theta^_t of E people with f_phi as the motion and their commands as the measurement (module docstring)."""

    def __init__(self, task: Task, model: RecurrentForm, start_std: Tensor):
        if model.cfg.simplex:
            raise ValueError("the command filter needs theta in box bounds, not a belief over a simplex")
        if start_std.shape != (model.cfg.d,) or not bool((start_std > 0).all()):
            raise ValueError(f"start_std must hold {model.cfg.d} positive entries, got {start_std.tolist()}")
        self.task, self.model = task, model.eval()
        self.start_std = start_std.double()

    def begin(self, episodes: int) -> Belief:
        """f_phi's start for E new people, with the spread of the training episodes' starts."""
        with torch.no_grad():
            theta, state = self.model.begin(episodes)
        cov = torch.diag_embed(self.start_std.square()).expand(episodes, -1, -1).clone()
        return Belief(theta.double(), cov, state)

    def condition(self, b: Belief, state: TaskState, u_h: Tensor) -> Belief:
        """The belief after seeing the command uH_t (E, m) at ``state`` (the EKF's update)."""
        b = self.spread(b)
        u_star, J, H = self._measure(b.theta, state)
        # The gain form inverts only the innovation's covariance: Sigma may be singular (an entry held at its bound).
        gain = torch.linalg.solve(torch.linalg.inv(H) + J @ b.cov @ J.transpose(1, 2), J @ b.cov).transpose(1, 2)  # (E, d, m)
        theta = b.theta + (gain @ (u_h - u_star).unsqueeze(-1)).squeeze(-1)
        low, high = self.model.low.double(), self.model.high.double()
        margin = EDGE * (high - low)
        theta = torch.maximum(torch.minimum(theta, high - margin), low + margin)
        keep = torch.eye(b.cov.shape[-1], dtype=b.cov.dtype) - gain @ J
        cov = keep @ b.cov @ keep.transpose(1, 2) + gain @ torch.linalg.solve(H, gain.transpose(1, 2))  # Joseph form: symmetric PSD
        return Belief(theta, cov, self.model.state_at(b.state, theta))

    def _measure(self, theta: Tensor, state: TaskState) -> tuple[Tensor, Tensor, Tensor]:
        """u*(theta) (E, m), its Jacobian J (E, m, d) and the command's precision H = 2 beta (R + B'PB) (E, m, m) at theta."""
        m = self.task.m
        with torch.enable_grad():
            at = theta.detach().repeat_interleave(m, 0).requires_grad_(True)  # m copies of each episode: one backward gives J
            copies = state.repeat(m)
            model = self.task.human_model(at, copies)
            if model.log_weights.shape[-1] != 1:
                raise ValueError(f"task {self.task.name}'s human is a mixture of {model.log_weights.shape[-1]} components; the command "
                                 "filter measures one")
            sol = lq.solve(model.lq)
            u_star = lq.optimal_action(model.lq, sol, copies.x[:, None, :])[:, 0]
            J = _jacobian(u_star, at, m)
        return u_star[::m].detach(), J, 2.0 * self.task.beta * sol.S[::m, 0].detach()

    def predict(self, b: Belief, state: TaskState, u_h: Tensor, next_state: TaskState) -> Belief:
        """The belief about theta_{t+1} after the step (x_t, uH_t, x_{t+1}) (the EKF's prediction through f_phi): ``move`` then
        ``spread`` in one pass through f_phi, for a caller that has no reply to send in between."""
        b = self.spread(b)
        theta, moved, F = self._through(b.theta, b.state, self.model.features(state.x, u_h, next_state.x, state.goal))
        return Belief(theta, self._moved_cov(theta, b.cov, F), moved)

    def move(self, b: Belief, state: TaskState, u_h: Tensor, next_state: TaskState) -> Belief:
        """theta^_{t+1} = f_phi(theta+, step_t), the half of predict the robot's next action needs; Sigma's move waits for spread."""
        b, d = self.spread(b), b.theta.shape[-1]
        features = self.model.features(state.x, u_h, next_state.x, state.goal)
        with torch.no_grad():  # on spread's d copies: a batch of one rounds z's last float32 bit otherwise
            copies = self.model.state_at(self.model.repeat_state(b.state, d), b.theta.repeat_interleave(d, 0))
            nxt, moved = self.model.advance(copies, features.repeat_interleave(d, 0))
        return Belief(nxt[::d].double(), b.cov, moved.first_of(d), Motion(b.theta, b.state, features))

    def spread(self, b: Belief) -> Belief:
        """Sigma_{t+1} = F Sigma+ F' for a pending move, F = d f_phi / d theta at theta+ (no pending move: ``b`` itself)."""
        if b.motion is None:
            return b
        _, _, F = self._through(b.motion.theta, b.motion.state, b.motion.features)
        return Belief(b.theta, self._moved_cov(b.theta, b.cov, F), b.state)

    def _through(self, theta: Tensor, state: RuleState, features: Tensor) -> tuple[Tensor, RuleState, Tensor]:
        """f_phi's move from theta+ (E, d) on d copies of each episode: theta^_{t+1} (E, d), its state and F (E, d, d)."""
        d = theta.shape[-1]
        with torch.enable_grad():
            at = theta.detach().repeat_interleave(d, 0).requires_grad_(True)  # d copies of each episode: one backward gives F
            nxt, moved = self.model.advance(self.model.state_at(self.model.repeat_state(state, d), at), features.repeat_interleave(d, 0))
            F = _jacobian(nxt.double(), at, d)  # (E, d, d)
        return nxt[::d].detach().double(), RuleState(moved.first_of(d).z.detach()), F

    def _moved_cov(self, theta: Tensor, cov: Tensor, F: Tensor) -> Tensor:
        """F Sigma+ F' where theta (E, d) is the moved estimate; an entry it holds at a bound keeps its variance."""
        # an entry f_phi holds at its bound has a zero row in F; passing it straight through keeps its variance, so that later
        # commands can still move it once f_phi lets it go
        low, high = self.model.low.double(), self.model.high.double()
        held = ((theta - low) <= 1.5 * EDGE * (high - low)) | ((high - theta) <= 1.5 * EDGE * (high - low))
        F = torch.where(held[..., None], torch.eye(F.shape[-1], dtype=F.dtype).expand_as(F), F)
        moved = F @ cov @ F.transpose(1, 2)
        return 0.5 * (moved + moved.transpose(1, 2))

    def observe(self, b: Belief, state: TaskState, u_h: Tensor, next_state: TaskState) -> Belief:
        """Condition on uH_t, then move through f_phi: the belief about theta_{t+1} from the steps up to t."""
        return self.predict(self.condition(b, state, u_h), state, u_h, next_state)


def _jacobian(y: Tensor, x: Tensor, k: int) -> Tensor:
    """Per-episode Jacobians dy_e/dx_e (E, k, d) of y (E k, k) in x (E k, d), whose rows are k copies of each episode's (episode-major).

    Copy i of an episode is differentiated in output i alone, so one backward pass gives every row: a pass per output costs
    the same again each time for the few episodes of a live session, and the rows are computed as they would be alone.
    """
    E = x.shape[0] // k
    (grad,) = torch.autograd.grad(y, x, grad_outputs=torch.eye(k, dtype=y.dtype).repeat(E, 1), allow_unused=True)
    return (torch.zeros_like(x) if grad is None else grad).reshape(E, k, -1).detach()


def command_filter(task: Task, model: FPhi, meta: dict[str, object]) -> CommandFilter | None:
    """The filter of a model fitted with a start per episode (its model.json's start block); None for any other model.

    An ensemble, a form the filter cannot run through (the transformer, a goal belief over a finite set), a model with a
    confidence head or one fitted with one shared start keeps f_phi's own recurrence. A start block that is not a spread
    per theta entry is an ArtifactError.
    """
    block = meta.get("start")
    if not isinstance(block, dict) or model.size > 1 or not form_of(model.cfg.arch).filters(model.cfg):
        return None
    std = block.get("std")
    try:
        values = torch.tensor([float(std[name]) for name in task.layout.names], dtype=torch.float64)  # type: ignore[index]
    except (KeyError, TypeError, ValueError):
        values = torch.tensor([math.nan])
    if values.shape != (task.layout.dim,) or not bool(torch.isfinite(values).all()) or bool((values < 0).any()):
        raise ArtifactError(f"model.json's start.std is {std}, expected a spread >= 0 for each of {list(task.layout.names)}; "
                            "fix: re-run `midle fit` with --force")
    recurrent = cast(RecurrentForm, model.member(0))  # every filterable form is recurrent
    return CommandFilter(task, recurrent, values.clamp_min(1e-6))  # a spread of 0 (best epoch 0): the filter is f_phi's recurrence


def filtered_thetas(belief: CommandFilter, seq: Sequences) -> Tensor:
    """The filter's theta^_t (B, T, d) for every step of padded episodes, each from the steps before t (padding is scored, then masked)."""
    B, T = seq.mask.shape
    b = belief.begin(B)
    out = []
    for t in range(T):
        out.append(b.theta)
        state = TaskState(seq.x[:, t], torch.zeros(B, dtype=torch.int64), seq.goal[:, t])
        b = belief.observe(b, state, seq.u_h[:, t], TaskState(seq.x_next[:, t], state.phase, seq.goal[:, t]))
    return torch.stack(out, dim=1)
