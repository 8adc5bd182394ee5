"""A simulated user study: participants, each a learner of its own, under robot strategies and dynamics.

A condition is a string of tokens joined by '/', '+', ',' or ';' (``active-teaching/bias-x``):
exactly one token is the robot's strategy, ``no-teaching`` (aliases ``passive-learn``,
``passive``) or ``active-teaching`` (``active-teach``, ``teaching``); the rest name the robot's
dynamics, a condition of the task (robot-arm: ``bias-x``, ``bias-y``) or nothing (the task's own).
The same strings are what ``midle report`` reads back for H6.

Design (the paper's section 7, within subjects): every participant takes every condition, in
``trials`` consecutive episodes each. A participant is a learner with a seed and an initial
internal model theta_0 of its own (the task's theta_0 jittered by ``task.demo_theta0_spread``,
as in demos: people differ in what they first believe), the same theta_0 at the start of every
condition (a new robot); within a condition each trial starts from the internal model the
previous trial ended with, so what was learnt carries over from trial to trial. Every
participant draws from random streams of its own, so adding participants leaves the others'
episodes unchanged.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.learners import Learner, LearnerConfig
from midle_cli.rollout import Dynamics, Robot, Trajectory, rollout
from midle_cli.tasks import Task

NO, ACTIVE = "no-teaching", "active-teaching"
STRATEGY_ALIASES = {"no-teaching": NO, "passive-learn": NO, "passive": NO,
                    "active-teaching": ACTIVE, "active-teach": ACTIVE, "teaching": ACTIVE}
CONDITION_STREAMS = 1_024  # a participant's stream in condition c is seeded participant_seed * CONDITION_STREAMS + c
PARTICIPANT_SEED_STRIDE = 1_000_003  # participant p of seed s has seed s * stride + p: distinct across seeds and participants


def parse_condition(condition: str) -> tuple[str | None, str]:
    """(strategy or None, dynamics) from a condition string such as 'active-teaching/bias-x'."""
    tokens = [t.strip() for t in re.split(r"[/+,;]", condition or "") if t.strip()]
    strategies = [STRATEGY_ALIASES[t.lower()] for t in tokens if t.lower() in STRATEGY_ALIASES]
    rest = [t for t in tokens if t.lower() not in STRATEGY_ALIASES]
    return (strategies[0] if len(strategies) == 1 else None), "/".join(rest)


class StudyCondition(NamedTuple):
    """One condition of the study: its label, strategy, dynamics and the task under that dynamics."""

    label: str
    strategy: str
    dynamics: str
    task: Task


def study_conditions(task: Task, labels: Sequence[str]) -> list[StudyCondition]:
    """The conditions ``labels`` name, each on ``task`` set to its dynamics; a UsageError names the first bad label."""
    out = []
    known = [c for c in type(task).conditions if c]
    for label in labels:
        strategy, dynamics = parse_condition(label)
        if strategy is None:
            example = f"{ACTIVE}/{known[0]}" if known else ACTIVE
            raise UsageError(f"--condition '{label}' names no single robot strategy (expected one of {NO}, {ACTIVE}); "
                             f"fix: e.g. --condition {example}")
        if dynamics and dynamics not in known:
            raise UsageError(f"--condition '{label}': dynamics '{dynamics}' is not a condition of task {task.name} "
                             f"(expected {', '.join(known) if known else 'none: this task has one dynamics'}); "
                             f"fix: --condition {strategy}{'/' + known[0] if known else ''}")
        out.append(StudyCondition(label, strategy, dynamics, task.replace(condition=dynamics) if dynamics else task))
    if len({(c.strategy, c.dynamics) for c in out}) < len(out):
        raise UsageError(f"--condition lists a condition twice ({', '.join(labels)}: the same strategy and dynamics); fix: give each once")
    return out


def participant_seeds(seed: int, participants: int) -> list[int]:
    """The seed of each participant of a study simulated with ``seed``."""
    return [seed * PARTICIPANT_SEED_STRIDE + p for p in range(participants)]


class StudyRun(NamedTuple):
    """The episodes of one condition's trial: one per participant, in participant order."""

    condition: int  # index into the study's conditions
    trial: int  # from 0
    trajectory: Trajectory  # (participants, T, ...)


RobotFor = Callable[[StudyCondition, Tensor], Robot]
"""Builds the robot of a condition for the participants' start thetas (participants, d) of a trial."""
DynamicsFor = Callable[[Task, int], Dynamics]
"""Builds the true physics of a condition's task for that many episodes."""


def simulate_study(
    conditions: Sequence[StudyCondition], learner: LearnerConfig, participants: int, trials: int, alpha: float, seed: int,
    robot_for: RobotFor, dynamics_for: DynamicsFor, progress: Callable[[int, int, str], None] | None = None,
) -> list[StudyRun]:
    """Every participant through every condition, ``trials`` episodes each, theta carried from trial to trial.

    ``progress(done, total, what)`` is called after each condition's trial.
    """
    seeds = participant_seeds(seed, participants)
    base = conditions[0].task
    theta0 = base.initial_theta(participants, Draws.per_row(seeds), demo=True)  # (P, d) each participant's prior
    runs = []
    for c, cond in enumerate(conditions):
        draws = Draws.per_row([s * CONDITION_STREAMS + c for s in seeds])
        theta = theta0.clone()
        for trial in range(trials):
            state, _ = cond.task.initial(participants, draws, demo=False)
            robot = robot_for(cond, theta)
            traj = rollout(cond.task, Learner(cond.task, learner), robot, state, theta, cond.task.steps, alpha, draws,
                           dynamics=dynamics_for(cond.task, participants))
            runs.append(StudyRun(c, trial, traj))
            if progress is not None:
                progress(len(runs), len(conditions) * trials, f"trial {trial + 1}/{trials} of {cond.label}")
            theta = traj.theta_next[:, -1].clone()  # the next trial starts where this one's learning ended
    return runs


def stack(runs: Sequence[StudyRun]) -> tuple[Trajectory, list[tuple[int, int, int]]]:
    """All runs' episodes in one trajectory, ordered by participant, condition and trial; and each episode's (p, c, trial)."""
    P = runs[0].trajectory.x.shape[0]
    keys = [(p, r.condition, r.trial) for r in runs for p in range(P)]
    order = sorted(range(len(keys)), key=lambda i: keys[i])
    index = torch.as_tensor(order)
    joined = Trajectory(*(torch.cat([getattr(r.trajectory, f) for r in runs])[index] for f in Trajectory._fields))
    return joined, [keys[i] for i in order]
