"""``fit.arch = auto``: f_phi's form chosen by how well it predicts new people's commands, the way the robot will use it.

A lab does not know its participants' learning rule, and the score that fits a form is not the
score that matters: the robot reads theta^_t through the command filter where the form allows one
(a recurrent form fitted with a start per episode), and from f_phi's own fitted start otherwise.
Each candidate is fitted to the same training episodes and scored on the same held-out ones by
the mean log-likelihood per command of the theta^_t the robot would hold at each step (from the
steps before t):

    score(form) = mean_t log P(uH_t | x_t; theta^_t),   theta^_t = filter_t (filterable) or f_phi_t (the rest)

The highest score wins; a tie (within ``TIE`` nats) goes to the earlier candidate in the list, so
the choice never depends on the order floating point sums happen to run in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch

from midle_cli.model.belief import CommandFilter, filtered_thetas
from midle_cli.model.fphi import FPhi
from midle_cli.model.sequences import Sequences
from midle_cli.model.train import score
from midle_cli.tasks import Task, TaskState

CANDIDATES = ("transformer", "gradient-step")
"""The default candidates: the paper's form and a gradient learner of fitted step. The adaptive form, meant to hold beyond one
family, is a candidate on request (fit.candidates): it won none of the fits measured (docs/forms.md) at 2.3x gradient-step's time."""
TIE = 1e-9
"""Scores closer than this (nats per command) are a tie, broken by the candidates' order."""


class Scored(NamedTuple):
    """One candidate's held-out score, as the robot would read theta^_t, and how it was read."""

    loglik: float
    read_by: str  # "command filter" or "f_phi's start"


def heldout_score(model: FPhi, task: Task, seq: Sequences, belief: CommandFilter | None) -> Scored:
    """Mean log P(uH_t | x_t; theta^_t) over the valid steps of held-out episodes ``seq``, theta^_t as the robot would hold it."""
    with torch.no_grad():
        if belief is None:
            s = score(model.eval(), task, seq)
            return Scored(float(s.loglik.sum() / seq.mask.sum()), "f_phi's start")
        m = seq.mask
        thetas = filtered_thetas(belief, seq)[m]
        state = TaskState(seq.x[m], torch.zeros(int(m.sum()), dtype=torch.int64), seq.goal[m])
        return Scored(float(task.log_likelihood(thetas, state, seq.u_h[m]).mean()), "command filter")


def choose(scores: Sequence[float]) -> int:
    """The position of the best score; a tie within TIE goes to the earliest, a non-finite score never wins over a finite one."""
    finite = [s if math.isfinite(s) else -math.inf for s in scores]
    best = max(finite)
    return next(i for i, s in enumerate(finite) if s >= best - TIE)


def selection_block(rows: list[dict[str, Any]], chosen: int) -> dict[str, Any]:
    """model.json's selection block: every candidate's row, the one chosen and the reason, in words."""
    pick = rows[chosen]
    others = [r for i, r in enumerate(rows) if i != chosen and r.get("heldout_loglik") is not None]
    margin = min((pick["heldout_loglik"] - r["heldout_loglik"] for r in others), default=None)
    reason = (f"{pick['form']}: the highest held-out log-likelihood per command ({pick['heldout_loglik']:.4g}, read by "
              f"{pick['read_by']})" + ("" if margin is None else f", {margin:.3g} above the next candidate"))
    if margin is not None and margin <= TIE:
        reason += " (a tie, broken by the candidates' order)"
    return {"candidates": rows, "chosen": pick["form"], "reason": reason}
