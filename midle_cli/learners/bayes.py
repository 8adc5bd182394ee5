"""``bayes``: a posterior over the task's finite theta set, updated by Bayes' rule (the paper's Bayesian learner).

    b_{t+1}(theta) ∝ P(u_t | x_t; theta)^eta b_t(theta),     theta_{t+1} = sum_theta b_{t+1}(theta) theta

over theta in ``task.theta_set()``, b_0 = ``task.prior_log_posterior(theta_0)``; eta = 1 is exact
Bayes, eta < 1 a conservative updater. The human acts under the belief: each command is drawn
under a theta drawn from b_t. The family state is the log-posterior (E, K).
"""

from __future__ import annotations

import torch
from torch import Tensor

from midle_cli.learners.base import Family, LearnerConfig, LearnerState, Step
from midle_cli.sources import OURS, PAPER
from midle_cli.tasks import Task, TaskState


class BayesStep(Step):
    """Exact (eta = 1) or tempered Bayesian updates of a belief over the task's theta set."""

    def __init__(self, task: Task, config: LearnerConfig):
        super().__init__(task, config)
        self.theta_set = task.theta_set()  # (K, d)

    def init(self, theta0: Tensor) -> LearnerState:
        log_posterior = self.task.prior_log_posterior(theta0)  # (E, K)
        return LearnerState(log_posterior.exp() @ self.theta_set, log_posterior)

    def mixture(self, ls: LearnerState) -> tuple[Tensor, Tensor] | None:
        assert ls.aux is not None  # init gives every bayes state its belief
        return self.theta_set, ls.aux

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        assert ls.aux is not None
        loglik = self.task.theta_set_log_likelihood(state, u)  # (E, K)
        log_posterior = torch.log_softmax(ls.aux + self.config.eta * loglik, dim=-1)
        return LearnerState(log_posterior.exp() @ self.theta_set, log_posterior)

    def with_theta(self, ls: LearnerState, theta: Tensor) -> LearnerState:
        return ls  # theta is the belief's mean: the belief, replayed from the observed steps, already holds it


RECORD = Family(
    name="bayes", step=BayesStep, summary="the paper's Bayesian learner", origin=PAPER,
    sources={"eta": OURS, "epsilon": OURS, "rule": OURS, "step_scale": OURS}, theta_set=True, reads_next_state=False,
)
