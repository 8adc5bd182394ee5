"""Whether a lab can trust theta^: checks of a fitted f_phi on demos, each naming the fix it points to, and one verdict.

f_phi always returns a theta^_t, and on a log that the task does not describe (absolute position targets read
as velocities, a goal the operator never aimed at, turned axes, other units) it returns a wrong one without a
sign. These checks look for the signs. Those of the data against the task, with no model:

- command type: least squares finds x'_i = (1 - k) x_i + k u_i, the step of a position target, not A = I;
- units: the logged state's scale is not the task's, or the logged B is over twice or under half the task's;
- axes: the logged B is the task's turned (orthogonal Procrustes), or theta sits on the diagonal of a B whose
  off-diagonal entries dominate;
- episodes: too few to fit learning dynamics and to judge them on held-out ones.

Those of theta^ and the LQ Boltzmann human at theta^ (uH ~ N(u*, H^-1), H = 2 beta (R + B'PB)):

- goal: the share of the motion the commands ask for (B u, away from the goal) that heads towards the goal; or a goal
  at the origin that the states never come near;
- bounds: the share of frames where theta^ is within 1 % of its range of a bound, per entry;
- movement: theta^ flat within episodes and the same across them (a constant, reported);
- gain: a form's fitted step along the evidence (a gradient learner's gain) negative for some entry: theta^ runs
  up the error the person is taken to reduce, so the people learn by a rule outside the form's family;
- held-out: log-likelihood per command on held-out episodes against the best constant theta (maximum
  likelihood on the training episodes), f_phi's own start held (no learning) and the noise floor (what a
  command drawn from the model itself scores);
- coverage: the share of held-out commands inside the model's 50 % and 90 % regions (chi^2 of the Mahalanobis
  distance); the beta that would make the spread right;
- identifiability: the Fisher information J'HJ of theta (J = du*/dtheta) over all commands and per episode,
  and an ensemble's spread: the entries the commands cannot pin down.

The verdict is "trust" when no check fails; otherwise the first failure in FIXES order names the first fix.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from midle_cli import lq
from midle_cli.errors import MidleError
from midle_cli.model.belief import CommandFilter, filtered_thetas
from midle_cli.model.ensemble import spread
from midle_cli.model.fphi import FPhi
from midle_cli.model.sequences import Sequences
from midle_cli.model.train import Scores, score
from midle_cli.tasks import Task, TaskState, checks
from midle_cli.tasks.identify import Identified, goal_gap, identify, target_entries

FIXES = ("command type", "units", "axes", "goal", "episodes", "bounds", "noise", "identifiability", "model")
"""What a failed check asks to fix, in the order to fix them: a later fix means little while an earlier one is wrong."""
EDGE = 0.01  # theta^ within this share of its range of a bound is at the bound
PINNED = 0.2  # more than this share of frames at a bound fails (theta^ off its bounds in at least 80 % of frames passes)
MIN_EPISODES, MIN_HELDOUT = 10, 3  # the paper fits 50 demos; a held-out verdict on fewer than 3 episodes is one person's
B_RATIO = 2.0  # logged B over twice (under half) the task's: other units or another grid
ROTATION = 0.5  # ||R - I||_F of the Procrustes rotation, about 20 degrees
TOWARD = 0.8  # under this share of the commanded motion heads for the goal: it aims elsewhere (simulated arm: 96 %, moved goal: 62 %)
FAR = 0.5  # a goal at the origin that the states come no nearer than this share of their motion in an episode was never mapped
HELDOUT_TOL = 0.02  # nats per command f_phi may trail a baseline by (round-off of a model that learnt no learning)
COVER_90, STRAY = 0.5, 2.0  # under half the commands in the 90 % region, or twice the model's spread: theta^'s error alone
# widens the spread too (a well-specified arm fitted by gradient-step: 61 % in the 90 % region, 1.44 times the spread)
FLAT = 0.01  # within-episode range and between-episode spread under this share of the range: theta^ is a constant
LOOSE, LOOSE_EPISODE, LOOSE_ENSEMBLE = 0.1, 0.5, 0.1  # standard errors (members' std) over these shares of the range
AGAINST = 0.01  # a negative gain counts once it is over 1 % of the largest entry's: below that the entry is not moved at all
ML_STEPS, ML_FRAMES = 40, 8192  # Adam steps and frames of the maximum-likelihood constant theta


@dataclass(frozen=True)
class Check:
    """One check: pass, fail, warn or n/a, its numbers in a line, and (failing) what to fix and how."""

    name: str
    status: str
    detail: str
    fix: str | None = None
    advice: str | None = None
    values: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        """The check as model.json / info.json hold it."""
        return {"name": self.name, "status": self.status, "detail": self.detail, "fix": self.fix, "advice": self.advice,
                "values": _rounded(self.values)}


@dataclass(frozen=True)
class Trust:
    """Every check of theta^ on some demos, and the verdict."""

    checks: tuple[Check, ...]
    episodes: int
    heldout: int
    frames: int

    @property
    def failed(self) -> list[Check]:
        """The failed checks, the first fix first."""
        return sorted((c for c in self.checks if c.status == "fail"), key=lambda c: FIXES.index(c.fix or "model"))

    @property
    def trusted(self) -> bool:
        """Whether no check fails."""
        return not self.failed

    def line(self) -> str:
        """The verdict in one line: trust, or not and the first thing to fix."""
        if self.trusted:
            warned = [c.name for c in self.checks if c.status == "warn"]
            note = f" (warnings: {', '.join(warned)})" if warned else ""
            return f"trust theta^: every check passes on {self.episodes} episodes, {self.heldout} held out{note}"
        first, rest = self.failed[0], sorted({c.fix or "model" for c in self.failed[1:]} - {self.failed[0].fix}, key=FIXES.index)
        also = f" (then: {', '.join(rest)})" if rest else ""
        return f"do not trust theta^: {first.detail}; first fix ({first.fix}): {first.advice}{also}"

    def as_json(self) -> dict[str, Any]:
        """model.json's and the predictions' trust block."""
        first = self.failed[0] if self.failed else None
        return {"trusted": self.trusted, "verdict": self.line(), "first_fix": first.fix if first else None,
                "episodes": self.episodes, "heldout_episodes": self.heldout, "frames": self.frames,
                "checks": [c.as_json() for c in self.checks]}


class _Flat(NamedTuple):
    """The valid frames of padded episodes, flattened, with each frame's episode position."""

    x: Tensor  # (N, n)
    u: Tensor  # (N, m) the human's command
    executed: Tensor  # (N, m) the command that moved the robot
    x_next: Tensor  # (N, n)
    goal: Tensor  # (N, n)
    episode: Tensor  # (N,) int64 position of the frame's episode

    def state(self, rows: Tensor | slice = slice(None)) -> TaskState:
        """The frames at ``rows`` as task states."""
        x = self.x[rows]
        return TaskState(x, torch.zeros(x.shape[0], dtype=torch.int64), self.goal[rows])


def assess(task: Task, model: FPhi, seq: Sequences, *, executed: Tensor | None = None,
           heldout: Sequence[int] | None = None, belief: CommandFilter | None = None, scores: Scores | None = None) -> Trust:
    """Every check of f_phi's theta^ on the episodes ``seq`` (``heldout``: positions judged as new people; default all).

    ``executed`` (B, T, m) is the command that moved the robot (default uH); ``scores`` f_phi's scores of ``seq`` when
    the caller has them; ``belief`` the robot's command filter, whose theta^ is scored beside f_phi's own.
    """
    with torch.no_grad():
        s = scores if scores is not None else score(model.eval(), task, seq)
    m = seq.mask
    episode = torch.arange(seq.episodes)[:, None].expand_as(m)[m]
    f = _Flat(seq.x[m], seq.u_h[m], (executed if executed is not None else seq.u_h)[m], seq.x_next[m], seq.goal[m], episode)
    held = sorted(set(heldout)) if heldout is not None else list(range(seq.episodes))
    theta = s.theta[m].double()
    found = [_episodes(seq.episodes, len(held)), *_dynamics(task, f), _bounds(task, theta), _movement(task, s.theta.double(), m),
             _gain(task, model)]
    human = _human(task, theta, f.state(), None if s.scale is None else s.scale[m])
    is_held = torch.isin(f.episode, torch.tensor(held, dtype=torch.int64))
    filtered = None
    if belief is not None:
        with torch.no_grad():
            part = seq.select(torch.tensor(held))
            thetas = filtered_thetas(belief, part)[part.mask]
            filtered = float(task.log_likelihood(thetas, f.state(is_held), f.u[is_held]).mean())
    found += [_heldout(task, s, m, f, is_held, human, filtered), _coverage(task, f, is_held, human), _goal(task, f),
              _identifiable(task, model, theta, f, human, seq, s)]
    return Trust(tuple(found), seq.episodes, len(held), int(m.sum()))


def negative_gains(model: FPhi, names: Sequence[str]) -> list[str]:
    """One phrase per theta entry whose fitted step runs against the human's prediction-error gradient (a negative gain).

    A gradient learner's gain below zero means the form moves theta^ up the very error the person is taken to reduce: the
    people learn by a rule outside the form's family, and a robot planning with it teaches the wrong way.
    """
    gains = [model.member(k).gains() for k in range(model.size)]
    found = [g for g in gains if g is not None]
    if not found:
        return []
    mean = torch.stack(found).double().mean(0)
    floor = AGAINST * float(mean.abs().max())  # a step this much smaller than the largest is no step, whatever its sign
    return [f"{name} (gain {float(g):.3g})" for name, g in zip(names, mean) if float(g) < -floor]


def _gain(task: Task, model: FPhi) -> Check:
    against = negative_gains(model, task.layout.names)
    if not against:
        has = any(model.member(k).gains() is not None for k in range(model.size))
        return Check("gain", "pass", "f_phi's fitted step follows the evidence for every entry") if has else \
            Check("gain", "n/a", "f_phi's form has no fitted step along the evidence")
    return Check("gain", "fail", f"f_phi's fitted step runs against the evidence for {', '.join(against)}", "model",
                 "the people learn by a rule outside this form's family: fit.arch=auto, or a form that holds beyond it (adaptive)",
                 {"against": against})


def _episodes(episodes: int, held: int) -> Check:
    values = {"episodes": episodes, "heldout": held, "min_episodes": MIN_EPISODES, "min_heldout": MIN_HELDOUT}
    detail = f"{episodes} episodes, {held} held out"
    if episodes >= MIN_EPISODES and held >= MIN_HELDOUT:
        return Check("episodes", "pass", detail, values=values)
    return Check("episodes", "fail", f"{detail}: learning dynamics fitted from so few, and judged on so few, say little", "episodes",
                 f"record more episodes (at least {MIN_EPISODES}, {MIN_HELDOUT} of them held out; the paper fits 50)", values)


def _dynamics(task: Task, f: _Flat) -> list[Check]:
    """The command-type, units and axes checks: the logged steps' least-squares A and B against the task's."""
    x, u, x_next, goal = (v.numpy() for v in (f.x, f.executed, f.x_next, f.goal))
    try:
        use_goal = task.n == task.m and bool(np.abs(goal).max() > 0)
        found = identify(x, u, x_next, goal if use_goal else None, bias="auto")
    except (MidleError, np.linalg.LinAlgError) as exc:
        why = f"the steps identify no dynamics ({str(exc).split(';')[0][:120]})"
        return [Check(name, "n/a", why) for name in ("command type", "units", "axes")]
    return [_command_type(found), _units(task, found, x), _axes(task, found)]


def _command_type(found: Identified) -> Check:
    targets = target_entries(found)
    pull = [round(1.0 - float(found.A[i, i]), 4) for i in range(min(found.A.shape[0], found.B.shape[1]))]
    values = {"target_entries": targets, "one_minus_A_diag": pull, "B_diag": [float(found.B[i, i]) for i in range(len(pull))]}
    if 2 * len(targets) <= found.A.shape[0]:
        return Check("command type", "pass", f"the steps identify A about I (1 - A_ii {pull})", values=values)
    ks = ", ".join(f"{pull[i]:.3g}" for i in targets)
    return Check("command type", "fail", f"the commands are absolute position targets, not velocities: the state closes a share "
                 f"k = {ks} of its gap to the command each step (x' = (1 - k) x + k u, entries {targets})", "command type",
                 '[source] command_type = "target" in the mapping (the command becomes target - state), then `midle task identify` '
                 "again", values)


def _units(task: Task, found: Identified, x: np.ndarray) -> Check:
    B_task = checks.true_B(task)
    ratio = float(np.linalg.norm(found.B)) / max(float(np.linalg.norm(B_task)), 1e-12)
    scale = checks.scale_warning(task, x)
    values = {"B_ratio": ratio, "scale_warning": scale}
    if scale is None and 1 / B_RATIO <= ratio <= B_RATIO:
        return Check("units", "pass", f"the logged B per step is {ratio:.3g} times the task's; the state's scale is the task's", values=values)
    detail = scale.split(": another")[0] if scale else f"the logged B per step is {ratio:.3g} times the task's"
    return Check("units", "fail", detail, "units", "map the state's and command's [units] (or [scale]) to the task's, or give "
                 "--task-file with the robot's own task (`midle task identify`)", values)


def _axes(task: Task, found: Identified) -> Check:
    B_task = checks.true_B(task)
    U, _, Vt = np.linalg.svd(B_task.T @ found.B)  # (m, m): the command-space rotation R that best maps B_task to the log's B
    turn = float(np.linalg.norm(U @ Vt - np.eye(U.shape[0])))
    dominated = _dominated_theta(task, B_task)
    values = {"rotation_from_task": turn, "dominated_theta": dominated}
    if turn <= ROTATION and not dominated:
        return Check("axes", "pass", f"the logged B is the task's turned by ||R - I|| = {turn:.3g}", values=values)
    if dominated:
        detail = f"theta holds {', '.join(dominated)}, but off-diagonal terms of B dominate them (or they are <= 0)"
        advice = "turn the command's axes onto the state's ([order] / [scale] command), or theta = the whole B (`midle task identify --theta full`)"
    else:
        detail = f"the logged commands move the state along axes turned from the task's (||R - I|| = {turn:.3g}, Procrustes)"
        advice = "put the command's axes in the state's order and sign ([order] / [scale] command in the mapping)"
    return Check("axes", "fail", detail, "axes", advice, values)


def _dominated_theta(task: Task, B: np.ndarray) -> list[str]:
    """theta's diagonal B entries that are <= 0 or smaller than an off-diagonal entry of their row or column (task files)."""
    out = []
    for name in task.layout.names:
        if not (name.startswith("B[") and name.endswith("]")) or "," not in name:
            continue
        i, j = (int(v) for v in name[2:-1].split(","))
        if i != j or i >= min(B.shape):
            continue
        others = [abs(B[i, k]) for k in range(B.shape[1]) if k != i] + [abs(B[k, i]) for k in range(B.shape[0]) if k != i]
        if B[i, i] <= 0 or (others and max(others) > abs(B[i, i])):
            out.append(name)
    return out


def _bounds(task: Task, theta: Tensor) -> Check:
    layout = task.layout
    if layout.simplex or layout.total > 0:
        return Check("bounds", "n/a", "theta holds probabilities (or keeps a fixed sum): certainty is not a bound")
    low, high = (torch.tensor(v, dtype=torch.float64) for v in (layout.low, layout.high))
    edge = EDGE * (high - low)
    at_low, at_high = (theta <= low + edge).double().mean(0), (theta >= high - edge).double().mean(0)
    shares = {n: {"low": float(a), "high": float(b)} for n, a, b in zip(layout.names, at_low, at_high)}
    worst = max(range(layout.dim), key=lambda i: float(at_low[i] + at_high[i]))
    share = float(at_low[worst] + at_high[worst])
    values = {"at_bound": shares, "share_max": share}
    if share <= PINNED:
        return Check("bounds", "pass", f"theta^ is off its bounds in {1 - share:.0%} or more of frames for every entry", values=values)
    side, bound = ("lower", layout.low[worst]) if at_low[worst] >= at_high[worst] else ("upper", layout.high[worst])
    return Check("bounds", "fail", f"theta^ {layout.names[worst]} sits at its {side} bound {bound:.4g} in {share:.0%} of frames",
                 "bounds", f"widen theta_{'low' if side == 'lower' else 'high'} of {layout.names[worst]} in the task file, once the "
                 "checks before it pass", values)


def _movement(task: Task, thetas: Tensor, mask: Tensor) -> Check:
    """How much theta^ moves within episodes and differs between them, as shares of its range."""
    width = (torch.tensor(task.layout.high, dtype=torch.float64) - torch.tensor(task.layout.low, dtype=torch.float64)).clamp_min(1e-12)
    theta = thetas[:, : mask.shape[1]]
    big, small = torch.where(mask[..., None], theta, -math.inf).amax(1), torch.where(mask[..., None], theta, math.inf).amin(1)
    within = ((big - small) / width).mean(0)  # (d,)
    means = (theta * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
    between = (means.std(0, correction=0) if means.shape[0] > 1 else torch.zeros_like(within)) / width
    values = {"within_episode_range": dict(zip(task.layout.names, within.tolist())),
              "between_episode_std": dict(zip(task.layout.names, between.tolist()))}
    if bool((within < FLAT).all() and (between < FLAT).all()):
        return Check("movement", "warn", f"theta^ is one constant: it moves {float(within.max()):.2%} of its range within episodes and "
                     f"differs {float(between.max()):.2%} between them (no learning found in these commands)", values=values)
    return Check("movement", "pass", f"theta^ moves up to {float(within.max()):.1%} of its range within episodes, differs up to "
                 f"{float(between.max()):.1%} between them", values=values)


class _Human(NamedTuple):
    """The LQ Boltzmann human at theta^, per frame: mean command, gain, precision and command offset."""

    u_star: Tensor  # (N, m)
    K: Tensor  # (N, m, n)
    H: Tensor  # (N, m, m)


def _human(task: Task, theta: Tensor, state: TaskState, scale: Tensor | None) -> _Human | None:
    """u*, K and H at theta^ for one-component humans (None for a mixture, such as a goal belief)."""
    with torch.no_grad():
        model = task.human_model(theta, state)
        if model.log_weights.shape[-1] != 1:
            return None
        sol = lq.solve(model.lq)
        u_star = lq.optimal_action(model.lq, sol, state.x[:, None, :])[:, 0]
        H = 2.0 * task.beta * sol.S[:, 0]
        if scale is not None:
            H = H * scale.double()[:, None, None]
        return _Human(u_star, sol.K[:, 0], H)


def _heldout(task: Task, s: Scores, mask: Tensor, f: _Flat, held: Tensor, human: _Human | None, filtered: float | None) -> Check:
    ll = float(s.loglik[mask][held].mean())
    start = s.theta[:, :1].expand_as(s.theta)[mask][held].double()
    with torch.no_grad():
        still = float(task.log_likelihood(start, f.state(held), f.u[held]).mean())
    name, constant = _best_constant(task, f, ~held if bool((~held).any()) else held, s.theta[mask].double())
    with torch.no_grad():
        const_ll = float(constant_loglik(task, constant, f.state(held), f.u[held]).mean())
    floor = None if human is None else float((0.5 * torch.logdet(human.H[held]) - 0.5 * task.m * math.log(2 * math.pi)).mean()
                                              - 0.5 * task.m)
    best = max(ll, filtered) if filtered is not None else ll
    values = {"loglik": ll, "filtered_loglik": filtered, "constant_loglik": const_ll, "constant_theta": constant.tolist(),
              "constant_is": name, "start_held_loglik": still, "noise_floor": floor}
    text = (f"held-out log-likelihood per command {best:.4g} (f_phi), {const_ll:.4g} (best constant theta), {still:.4g} "
            f"(f_phi's start held)" + ("" if floor is None else f", {floor:.4g} (noise floor)"))
    if best >= max(const_ll, still) - HELDOUT_TOL:
        return Check("held-out", "pass", text, values=values)
    return Check("held-out", "fail", text + ": learning fits held-out commands worse than no learning", "model",
                 "fit f_phi longer, from more episodes, or in another form (fit.arch); theta^'s motion is not supported", values)


def _best_constant(task: Task, f: _Flat, rows: Tensor, theta_hat: Tensor) -> tuple[str, Tensor]:
    """The constant theta of highest log-likelihood on the frames at ``rows``: the best of theta^'s mean, theta_0, theta*, refined by
    ML_STEPS of Adam (box bounds) on at most ML_FRAMES evenly spaced frames."""
    index = torch.nonzero(rows).squeeze(1)
    index = index[torch.linspace(0, len(index) - 1, min(len(index), ML_FRAMES)).long()]
    state, u = f.state(index), f.u[index]
    layout = task.layout
    candidates = {"mean of theta^_t": theta_hat.mean(0), "theta_0": torch.tensor(task.theta_0, dtype=torch.float64),
                  "theta*": torch.tensor(task.theta_star, dtype=torch.float64)}

    def mean_ll(theta: Tensor) -> Tensor:
        return constant_loglik(task, layout.project(theta), state, u).mean()

    with torch.no_grad():
        name = max(candidates, key=lambda k: float(mean_ll(candidates[k])))
    best = layout.project(candidates[name])
    if layout.simplex or layout.total > 0:
        return name, best
    low, high = (torch.tensor(v, dtype=torch.float64) for v in (layout.low, layout.high))
    share = ((best - low) / (high - low)).clamp(EDGE, 1 - EDGE)
    z = torch.logit(share).clone().requires_grad_(True)
    optimiser = torch.optim.Adam([z], lr=0.2)
    with torch.enable_grad():
        for _ in range(ML_STEPS):
            loss = -mean_ll(low + (high - low) * torch.sigmoid(z))
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        refined = low + (high - low) * torch.sigmoid(z)
        return ("maximum likelihood", refined.detach()) if float(mean_ll(refined)) > float(mean_ll(best)) else (name, best)


def constant_loglik(task: Task, theta: Tensor, state: TaskState, u: Tensor) -> Tensor:
    """log P(uH | x; theta) (N,) of one theta (d,) at every frame; one Riccati solution where the human's A, B, Q, R do not vary."""
    N = state.x.shape[0]
    hm = task.human_model(theta[None].expand(N, -1), state)
    model = hm.lq
    matrices = (model.A, model.B, model.Q, model.R)  # (N, C, ., .) per frame, or (., .) shared
    if not all(v.dim() <= 2 or bool((v == v[:1]).all()) for v in matrices):
        logp = lq.log_likelihood(model, lq.solve(model), state.x[:, None, :], u[:, None, :], task.beta)  # (N, C)
    else:  # the goal and the command offset vary per frame, the Riccati equation does not
        A, B, Q, R = (v[:1] if v.dim() > 2 else v for v in matrices)
        sol = lq.solve(lq.LQModel(A, B, Q, R, model.x_goal[:1], model.u_offset[:1]))
        K, H = sol.K.reshape(-1, task.m, task.n), 2.0 * task.beta * sol.S.reshape(-1, task.m, task.m)  # (C or 1, m, n), (C or 1, m, m)
        d = u[:, None, :] - (model.u_offset - ((state.x[:, None, :] - model.x_goal)[..., None, :] @ K.transpose(1, 2))[..., 0, :])
        logdet = 2.0 * torch.log(torch.diagonal(torch.linalg.cholesky(H), dim1=-2, dim2=-1)).sum(-1)  # (C,)
        logp = 0.5 * logdet - 0.5 * task.m * math.log(2.0 * math.pi) - 0.5 * ((d[..., None, :] @ H)[..., 0, :] * d).sum(-1)
    return hm.log_weights[:, 0] + logp[:, 0] if logp.shape[-1] == 1 else torch.logsumexp(hm.log_weights + logp, dim=-1)


def _coverage(task: Task, f: _Flat, held: Tensor, human: _Human | None) -> Check:
    if human is None:
        return Check("coverage", "n/a", "the human is a mixture (a goal belief): no one Gaussian to cover the commands")
    r = (f.u - human.u_star)[held]  # (N, m)
    H = human.H[held]
    q = (r[:, None, :] @ H @ r[:, :, None]).reshape(-1)  # Mahalanobis distances, chi^2(m) for a right model
    pit = torch.special.gammainc(torch.tensor(task.m / 2, dtype=torch.float64), q / 2)
    c50, c90 = float((pit <= 0.5).double().mean()), float((pit <= 0.9).double().mean())
    spread_ratio = float(q.mean()) / task.m
    bias = r.mean(0)
    bias_share = float((bias @ H.mean(0) @ bias) / max(float(q.mean()), 1e-300))
    beta = task.beta / spread_ratio
    values = {"cover_50": c50, "cover_90": c90, "mahalanobis_per_entry": spread_ratio, "bias_share": bias_share, "beta_fitting_spread": beta}
    text = f"{c50:.0%} / {c90:.0%} of held-out commands fall in the model's 50 % / 90 % regions"
    if c90 >= COVER_90 and math.sqrt(spread_ratio) <= STRAY:
        wide = c50 > 0.8 and c90 > 0.99
        return Check("coverage", "warn" if wide else "pass", text + (f": the commands vary less than beta {task.beta:g} says "
                     f"(beta about {beta:.3g} fits their spread)" if wide else ""), values=values)
    return Check("coverage", "fail", text + f": the commands stray {math.sqrt(spread_ratio):.3g} times as far from u* as beta "
                 f"{task.beta:g} allows ({bias_share:.0%} of it a constant offset)", "noise",
                 f"beta = {beta:.3g} in the task file (the spread of the commands around u*), once the checks before it pass", values)


def _goal(task: Task, f: _Flat) -> Check:
    """Whether the commands head for the goal: the share of the motion they ask for (|B u| per frame, away from the goal) that
    points towards it."""
    if task.m < task.n:
        return Check("goal", "n/a", "fewer commands than states: a command's direction does not say where the state should go")
    x, u, goal = f.x.numpy(), f.u.numpy(), f.goal.numpy()
    lengths = np.bincount(f.episode.numpy()).tolist()
    toward = goal - x  # (N, n)
    moves = u @ checks.true_B(task).T  # (N, n) where each command alone would move the state
    step = float(np.median(np.linalg.norm(f.x_next.numpy() - x, axis=1)))
    away = np.linalg.norm(toward, axis=1) > 2 * step  # near the goal a command's direction is noise
    size = np.linalg.norm(moves, axis=1)
    cos = (moves * toward).sum(1) / np.maximum(size * np.linalg.norm(toward, axis=1), 1e-300)
    weight = size * away  # each command counts by how far it moves the state: a still operator's jitter counts little
    share = float((weight * (cos > 0)).sum() / weight.sum()) if weight.sum() > 0 else 1.0
    origin, (nearest, extent) = bool((goal == 0).all()), goal_gap(x, goal, lengths)
    values = {"toward_share": share, "median_cos": float(np.median(cos[away])) if bool(away.any()) else None,
              "frames_away": float(away.mean()), "goal_is_origin": origin, "nearest_median": nearest, "state_extent_median": extent}
    advice = ('[signals] goal = the target\'s own fields (an object\'s pose, a marker), "final" (each episode\'s last state, a '
              'reach) or "segment_end" with [signals] segment (a pick: each phase ends where the hand closes or opens)')
    if origin and nearest > FAR * extent:
        return Check("goal", "fail", f"the goal is the origin (no goal in the mapping?), which the states come no nearer than "
                     f"{nearest:.3g} (median per episode; they move {extent:.3g} in one)", "goal", advice, values)
    text = f"{share:.0%} of the motion the commands ask for, away from the goal, heads towards it"
    if share >= TOWARD:
        return Check("goal", "pass", text, values=values)
    return Check("goal", "fail", text + " (a person heading for the goal: most; at random: half): the commands aim elsewhere",
                 "goal", advice, values)


def _identifiable(task: Task, model: FPhi, theta: Tensor, f: _Flat, human: _Human | None,
                  seq: Sequences, s: Scores) -> Check:
    """Standard errors of theta from the Fisher information J'HJ of the commands (all, and per episode), as shares of the range."""
    width = (torch.tensor(task.layout.high, dtype=torch.float64) - torch.tensor(task.layout.low, dtype=torch.float64)).clamp_min(1e-12)
    members = None
    if model.size > 1:
        with torch.no_grad():
            steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
            members = (spread(model.member_thetas(steps)[:, :, :-1])[seq.mask].mean(0) / width).tolist()
    if human is None:
        return Check("identifiability", "n/a", "the human is a mixture: no Fisher information of one Gaussian", values={"ensemble_spread": members})
    with torch.enable_grad():
        at = theta.detach().clone().requires_grad_(True)
        hm = task.human_model(at, f.state())
        u_star = lq.optimal_action(hm.lq, lq.solve(hm.lq), f.x[:, None, :])[:, 0]
        rows = [torch.autograd.grad(u_star[:, i].sum(), at, retain_graph=True, allow_unused=True)[0] for i in range(task.m)]
    J = torch.stack([torch.zeros_like(at) if g is None else g for g in rows], dim=1).detach()  # (N, m, d)
    info = J.transpose(1, 2) @ human.H @ J  # (N, d, d)
    E, d = int(f.episode.max()) + 1, task.layout.dim
    per_episode = torch.zeros(E, d, d, dtype=torch.float64).index_add_(0, f.episode, info)
    se_all = torch.linalg.pinv(info.sum(0)).diagonal().clamp_min(0).sqrt() / width
    se_episode = torch.linalg.pinv(per_episode).diagonal(dim1=1, dim2=2).clamp_min(0).sqrt().median(0).values / width
    names = task.layout.names
    values = {"se_all": dict(zip(names, se_all.tolist())), "se_episode": dict(zip(names, se_episode.tolist())), "ensemble_spread":
              None if members is None else dict(zip(names, members))}
    loose = [n for n, v in zip(names, se_all.tolist()) if not v <= LOOSE]
    if loose:
        return Check("identifiability", "fail", f"the commands cannot pin down {', '.join(loose)} (standard error over {LOOSE:.0%} of "
                     "its range from every command)", "identifiability", f"drop {', '.join(loose)} from theta in the task file", values)
    vague = [n for n, v in zip(names, se_episode.tolist()) if not v <= LOOSE_EPISODE]
    vague += [n for n, v in zip(names, members or []) if v > LOOSE_ENSEMBLE and n not in vague]
    text = f"standard error from one episode's commands up to {float(se_episode.max()):.1%} of theta's range"
    if vague:
        return Check("identifiability", "warn", text + f": one episode does not pin down {', '.join(vague)}", values=values)
    return Check("identifiability", "pass", text, values=values)


def _rounded(value: Any) -> Any:
    """Floats to 6 significant digits (and NaN/inf to None) for JSON that a person reads."""
    if isinstance(value, float):
        return float(f"{value:.6g}") if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value
