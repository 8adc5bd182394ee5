"""The Oracle as the better of several robots (``teach.oracle_seeds``): each scored on the same held-out people.

One PPO Oracle moves by about a fifth with its training seed, and a planner that looks a whole
episode ahead can beat it, so a single seed is a noisy reference. Under ``teach.oracle_seeds = N``
teach trains N PPO seeds and builds the whole-episode planner (teach.mpc with horizon = task.steps),
rolls each out against the true learner on the same SELECTION_EPISODES held-out episodes, and keeps
the one of lowest mean theta-error AUC (the metric of H2's ratio). The held-out episodes start as
evaluation's do (the task's evaluation start states, theta_0 drawn with the demos' spread) and draw
every number from teach.seed + SELECTION_STREAM_OFFSET: a stream apart from teach's environments,
its warm start's, and evaluate's seeds, so the choice is not made on the episodes it is judged on.
Every candidate sees the same people and noise (common random numbers); ties go to the earlier one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.learners import Learner
from midle_cli.rollout import Robot, rollout
from midle_cli.tasks import Task
from midle_cli.teaching.metrics import episode_summary, step_metrics

SELECTION_STREAM_OFFSET = 5_000_011
"""The held-out episodes draw from teach.seed + this (one shared stream)."""
SELECTION_EPISODES = 64
"""Held-out episodes each candidate is scored on (one batch)."""
ORACLE_SEED_STRIDE = 1_000_000
"""PPO candidate k trains with teach.seed + k x this: its environments' streams (seed + i, i < n_envs) apart from the others'."""
MAX_ORACLE_SEEDS = 16
"""Most PPO seeds one Oracle is chosen from (each is a whole PPO training)."""


class Candidate(NamedTuple):
    """One robot the Oracle may be: its record in policy.json and how to build it for a batch whose people start at theta0."""

    record: dict[str, Any]
    robot: Callable[[Tensor], Robot]


def held_out_auc(task: Task, learner: Learner, robot: Callable[[Tensor], Robot], alpha: float, seed: int,
                 episodes: int = SELECTION_EPISODES) -> float:
    """Mean theta-error AUC of ``robot(theta0)`` against the true learner over the held-out episodes of teach seed ``seed``."""
    draws = Draws.shared(seed + SELECTION_STREAM_OFFSET)
    state, _ = task.initial(episodes, draws, demo=False)
    theta0 = task.initial_theta(episodes, draws, demo=True)  # (E, d) people who begin apart, as evaluate.people = demos
    traj = rollout(task, learner, robot(theta0), state, theta0, task.steps, alpha, draws)  # with gradients: a planner takes them
    return float(episode_summary(step_metrics(task, traj)).theta_error_auc.mean())


def choose(task: Task, learner: Learner, candidates: list[Candidate], alpha: float, seed: int,
           episodes: int = SELECTION_EPISODES) -> tuple[int, dict[str, Any]]:
    """The index of the best candidate and policy.json's ``oracle_choice``: every candidate's record with its score."""
    scored = [{**c.record, "theta_error_auc": round(held_out_auc(task, learner, c.robot, alpha, seed, episodes), 6)} for c in candidates]
    best = min(range(len(scored)), key=lambda i: (scored[i]["theta_error_auc"], i))  # ties: the earlier candidate
    return best, {"metric": "mean theta_error_auc over the held-out episodes (lower is better)", "episodes": episodes,
                  "stream": seed + SELECTION_STREAM_OFFSET, "candidates": scored, "chosen": best}
