"""Checks that logged demos fit the task they are given: the state's scale, the dynamics' B, a fit against constant theta.

A wrong task (joint angles fed as an end-effector position in metres, a robot ten times
slower than the task says) still fits, badly and silently; these checks turn it into warnings
with the numbers. The state's scale is compared per entry with the task's own (its demo starts
and goals), the identified B (per second, so that any --fps compares) with the task's true B.
"""

from __future__ import annotations

import numpy as np
import torch

from midle_cli.errors import MidleError
from midle_cli.tasks.base import Task, TaskState
from midle_cli.tasks.identify import identify

SCALE_RATIO = 5.0  # a state entry this many times larger than the task's is another quantity or unit (rad as m, mm as m)
SMALL_RATIO = 50.0  # this many times smaller is another unit too (m read as km); a person using part of the workspace is not
B_MISMATCH = 0.5  # relative (Frobenius) difference of B per second beyond which the dynamics are another robot's


def constant_reference(task: Task, x: np.ndarray, goal: np.ndarray, u_h: np.ndarray,
                       theta_hat: np.ndarray) -> tuple[list[float], np.ndarray, str]:
    """The best constant theta (of theta^'s mean, theta_0, theta*) by mean log P(uH | x), its log-likelihood per frame, its name.

    A human who does not learn is the reference a model of learning must beat: an episode whose log-likelihood under
    theta^_t is below this one's fits worse than no learning at all (a wrong task, or a poor model).
    """
    as_tensor = lambda v: torch.from_numpy(np.array(v, dtype=np.float64))  # noqa: E731 - a copy: demos columns are read-only
    state = TaskState(as_tensor(x), torch.zeros(len(x), dtype=torch.int64), as_tensor(goal))
    u = as_tensor(u_h)
    candidates = {"mean of theta^_t": theta_hat.mean(0), "theta_0": np.asarray(task.theta_0), "theta*": np.asarray(task.theta_star)}
    best: tuple[float, str, np.ndarray, np.ndarray] | None = None
    for name, value in candidates.items():
        theta = task.layout.project(torch.as_tensor(value, dtype=torch.float64)[None].expand(len(x), -1))
        with torch.no_grad():
            loglik = task.log_likelihood(theta, state, u).numpy()  # (N,)
        if best is None or loglik.mean() > best[0]:
            best = (float(loglik.mean()), name, theta[0].numpy(), loglik)
    assert best is not None  # three candidates
    return [float(v) for v in best[2]], best[3], best[1]


def worse_than_constant(loglik: np.ndarray, reference: np.ndarray, lengths: list[int]) -> list[bool]:
    """Per episode (frames contiguous, ``lengths`` each): whether its mean log-likelihood is below the constant theta's."""
    bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return [bool(loglik[a:b].mean() < reference[a:b].mean()) for a, b in zip(bounds[:-1], bounds[1:])]


def task_scale(task: Task) -> np.ndarray:
    """(n,) the 99th percentile of |x| over the task's demo starts and goals: the size its states have."""
    state, _ = task.initial(512, torch.Generator().manual_seed(0), demo=True)
    values = torch.cat([state.x.abs(), state.goal.abs()]).numpy()
    return np.percentile(values, 99, axis=0)


def true_B(task: Task) -> np.ndarray:
    """(n, m) the task's true input matrix (from its LQ model of the true dynamics)."""
    state, _ = task.initial(1, torch.Generator().manual_seed(0), demo=True)
    B = task.true_model(state).B
    return B.reshape(-1, task.n, task.m)[0].numpy()


def scale_warning(task: Task, x: np.ndarray) -> str | None:
    """A warning when an entry of the logged states is SCALE_RATIO times larger (SMALL_RATIO smaller) than the task's, else None."""
    data = np.percentile(np.abs(x), 99, axis=0)
    ref = task_scale(task)
    floor = 1e-6 * max(float(ref.max()), 1e-12)
    odd = [i for i in range(len(ref)) if max(data[i], ref[i]) > floor
           and not 1 / SMALL_RATIO <= max(data[i], floor) / max(ref[i], floor) <= SCALE_RATIO]
    if not odd:
        return None
    entries = ", ".join(f"entry {i}: {data[i]:.3g} vs {ref[i]:.3g}" for i in odd)
    return (f"the logged state's scale is not task {task.name}'s ({entries}; 99th percentile of |x|, logged vs task): "
            f"another quantity or unit (joint angles for a position in metres?); fix: map the right fields and [units], "
            f"or give --task-file with your robot's task")


def dynamics_warning(task: Task, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, fps: float, task_dt: float) -> str | None:
    """A warning when B identified from the logged steps differs from the task's by more than B_MISMATCH (per second)."""
    try:
        found = identify(x, u, x_next).B * fps
    except (MidleError, np.linalg.LinAlgError):  # too few or degenerate steps: nothing to compare, the fit will say so
        return None
    ref = true_B(task) / task_dt
    diff = float(np.linalg.norm(found - ref)) / max(float(np.linalg.norm(ref)), 1e-12)
    if diff <= B_MISMATCH:
        return None
    show = lambda M: np.array2string(M, precision=3, separator=", ", suppress_small=True).replace("\n", "")  # noqa: E731
    return (f"the logged dynamics are not task {task.name}'s: B identified by least squares {show(found)} per s, the task's "
            f"{show(ref)} per s ({diff:.0%} apart); fix: midle task identify --demos ID --out robot.toml, then --task-file robot.toml")
