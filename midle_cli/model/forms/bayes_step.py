"""f_phi as a tempered Bayesian learner over the task's finite theta set, of fitted temperature.

    z_{t+1} = log_softmax(z_t + gain * l_t),   l_t,k = log P(u_t | x_t; theta_k),   theta_t = softmax(z_t)

with u_t the executed command the step gives back (the task's evidence, in the goal's frame). The
task's ``bayes`` learner is the member with gain = its eta and the start at its prior; the fit finds both.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from midle_cli.errors import UsageError
from midle_cli.model.forms.rule import RecurrentForm
from midle_cli.model.fphi import ModelConfig
from midle_cli.model.sequences import Sequences
from midle_cli.tasks import Task

Evidence = Callable[[Tensor, Tensor], Tensor]
"""A Bayesian learner's evidence from a step in the goal's frame: (x_t - x_g (B, n), x_{t+1} - x_g (B, n)) -> log P(u_t | x_t; theta_k) (B, K)."""


class BayesStepForm(RecurrentForm):
    """The log-probabilities over the task's theta set moved by a fitted multiple of each step's evidence (module docstring)."""

    def __init__(self, cfg: ModelConfig, task: Task):
        super().__init__(cfg)
        if not cfg.simplex or cfg.confidence > 0:
            raise ValueError("the bayes-step form of f_phi needs theta as a goal belief over a finite set and no confidence head")
        self.evidence: Evidence = task.goal_relative_evidence
        self.gain = nn.Parameter(torch.zeros(1))

    def gains(self) -> Tensor | None:
        """The multiple of the evidence, one for every entry of the belief."""
        return self.gain.detach().double().expand(self.cfg.d)

    def use_task(self, task: Task) -> None:
        """Weigh the evidence under this task's constants from now on."""
        self.evidence = task.goal_relative_evidence

    def _step(self, z: Tensor, step: Tensor) -> Tensor:
        n, m = self.cfg.n, self.cfg.m
        raw = step.double() * self.feature_std.double() + self.feature_mean.double()
        evidence = self.evidence(raw[:, :n], raw[:, n + m:])  # (B, K) log P(u_t | x_t; theta_k)
        return torch.log_softmax(z.double() + self.gain.double() * evidence, dim=-1).float()


def check_evidence_frame(task: Task, seq: Sequences, source: str, form: str) -> None:
    """Refuse bayes-step where theta is not a goal belief over a finite set or the demos' goal is not the task's one goal.

    The form reads the executed command back from each goal-relative step, which needs the goal itself.
    """
    fix = "fix: --set fit.arch=rule"
    try:
        task.theta_set()
        goal = task.frame_goal()
    except NotImplementedError:
        raise UsageError(f"fit.arch={form}: task {task.name}'s human is not a Bayesian learner over a finite set of thetas with one "
                         f"goal; {fix}") from None
    gap = float((seq.goal[seq.mask] - goal).abs().max()) if bool(seq.mask.any()) else 0.0
    if gap > 1e-5:  # demos store positions in float32
        raise UsageError(f"fit.arch={form}: {source}: the demos' goal moves {gap:.3g} from task {task.name}'s one goal "
                         f"{goal.tolist()}; {fix}")
