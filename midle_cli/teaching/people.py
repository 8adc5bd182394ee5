"""Who evaluate's people are and which random streams they draw from (``evaluate.people``, ``evaluate.streams``).

People. ``demos``: each evaluated person's theta_0 is drawn as a demo's is (the task's theta_0
jittered by ``task.demo_theta0_spread``, then kept within theta's bounds), so the robots face people
who begin apart, as the people f_phi was fitted to did. ``prior``: every person starts at the
task's theta_0 exactly (every evaluation made before the setting). The drawn theta_0 come from a
stream of their own, seed + PEOPLE_STREAM_OFFSET, so a seed's start states and every later draw
are the ones ``prior`` gives: the two settings differ in theta_0 alone.

Streams. ``separate``: evaluation seed s draws from ``Generator(s + EVALUATION_STREAM_OFFSET)``.
``shared``: from ``Generator(s)``, the stream teach's PPO environment s draws from too (teach
seeds environment i with teach.seed + i), so evaluation seed 0's first start state was the one
teach's first environment trained on (every evaluation made before the setting).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from midle_cli.draws import Draws
from midle_cli.tasks import Task

DEMOS, PRIOR = "demos", "prior"
PEOPLE = (DEMOS, PRIOR)
"""evaluate.people: each person's theta_0 drawn with the demos' spread, or every person at the task's theta_0."""
SEPARATE, SHARED_STREAMS = "separate", "shared"
STREAMS = (SEPARATE, SHARED_STREAMS)
"""evaluate.streams: evaluation seeds on streams apart from teach's environments, or on the same ones."""
EVALUATION_STREAM_OFFSET = 3_000_017
"""Evaluation seed s draws from s + this (streams = separate): apart from teach's environments (teach.seed + i, i < n_envs),
its warm start's (+ 2,000,029) and the Random baseline's (+ 1,000,003)."""
PEOPLE_STREAM_OFFSET = 4_000_037
"""Evaluation seed s draws its people's theta_0 from s + this (people = demos)."""
HIGHEST_OFFSET = max(EVALUATION_STREAM_OFFSET, PEOPLE_STREAM_OFFSET)
"""The largest amount an evaluation seed is shifted by, for the range of evaluate.seed."""


def evaluation_draws(seeds: Sequence[int], streams: str) -> Draws:
    """The draws of evaluation seeds ``seeds``, one block (a shared stream) per seed, on the streams ``streams`` names."""
    shift = EVALUATION_STREAM_OFFSET if streams == SEPARATE else 0
    return Draws.blocks([int(s) + shift for s in seeds])


def people_theta0(task: Task, theta0: Tensor, seeds: Sequence[int], people: str) -> Tensor:
    """The theta_0 (E, d) of the people of ``seeds`` (E / len(seeds) each, seed-major): the task's ``theta0`` (prior), or drawn.

    ``theta0`` is what ``task.initial`` gave the evaluation episodes (the task's theta_0 in every row).
    """
    if people == PRIOR:
        return theta0
    return task.initial_theta(theta0.shape[0], Draws.blocks([int(s) + PEOPLE_STREAM_OFFSET for s in seeds]), demo=True)
