"""``kalman``: a normative learner, an extended Kalman filter over theta that keeps its own uncertainty.

The human treats theta as an unknown constant with a Gaussian belief N(theta_t, Sigma_t) and
each step's outcome as a noisy measurement of it, their own prediction linearised in theta:

    r_t = x_{t+1} - x^_{t+1}(theta_t),      H_t = d x^_{t+1} / d theta  at theta_t      (n x d)
    S_t = H_t Sigma_t H_t' + sigma^2 I,     K_t = Sigma_t H_t' S_t^{-1}
    theta_{t+1} = Pi[ theta_t + eta K_t r_t ]
    Sigma_{t+1} = Sigma_t - K_t S_t K_t' + q^2 I,          Sigma_0 = prior_std^2 I

eta = 1 is the filter itself (a larger or smaller gain models over- or under-reaction). The
ideal observer of Bayesian models of perception and motor learning (Koerding and Wolpert
2004; the Kalman-filter account of motor adaptation, Burge, Ernst and Banks 2008): it learns
fast while unsure and slows as its certainty grows, and weighs a step by how much it says
about theta. The family state is Sigma (E, d, d).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from midle_cli.learners.base import Family, LearnerConfig, LearnerState, Step, positive, prediction_jacobian
from midle_cli.sources import OURS
from midle_cli.tasks import Task, TaskState


@dataclass(frozen=True)
class KalmanConfig(LearnerConfig):
    """The filter's gain multiplier, its measurement noise, prior and process noise."""

    name: str = "kalman"
    noise: float = 0.1
    """sigma: std of the noise the human expects in each state entry of a step (state units)."""
    prior_std: float = 0.3
    """Std of the human's prior belief about every theta entry (theta units)."""
    process_std: float = 0.0
    """q: std of the drift the human expects theta to make per step (0: theta is a constant of the world)."""

    def check(self, task: Task) -> None:
        positive("noise", self.noise, KalmanConfig.noise)
        positive("prior_std", self.prior_std, KalmanConfig.prior_std)
        positive("process_std", self.process_std, KalmanConfig.process_std, strict=False)


class KalmanStep(Step):
    """One extended-Kalman-filter update of every human's belief N(theta, Sigma)."""

    def init(self, theta0: Tensor) -> LearnerState:
        assert isinstance(self.config, KalmanConfig)
        E, d = theta0.shape
        eye = torch.eye(d, dtype=theta0.dtype)
        return LearnerState(theta0, (self.config.prior_std**2 * eye).expand(E, d, d).clone())  # (E, d, d)

    def update(self, ls: LearnerState, state: TaskState, u_h: Tensor, u: Tensor, x_next: Tensor) -> LearnerState:
        assert ls.aux is not None and isinstance(self.config, KalmanConfig)
        cfg, sigma = self.config, ls.aux
        x_hat, H = prediction_jacobian(self.task, ls.theta, state, u_h)  # (E, n), (E, n, d)
        r = x_next - x_hat  # (E, n) the innovation
        n, d = H.shape[1], H.shape[2]
        S = H @ sigma @ H.transpose(1, 2) + cfg.noise**2 * torch.eye(n, dtype=H.dtype)  # (E, n, n)
        gain = torch.linalg.solve(S, H @ sigma).transpose(1, 2)  # (E, d, n) K = Sigma H' S^{-1}, S and Sigma symmetric
        theta = ls.theta + cfg.eta * (gain @ r[..., None])[..., 0]
        sigma = sigma - gain @ S @ gain.transpose(1, 2) + cfg.process_std**2 * torch.eye(d, dtype=H.dtype)
        return LearnerState(self.project(theta), 0.5 * (sigma + sigma.transpose(1, 2)))  # kept symmetric against rounding


RECORD = Family(
    name="kalman", step=KalmanStep, config=KalmanConfig, settings=("eta", "noise", "prior_std", "process_std"), origin=OURS,
    summary="a normative learner: an extended Kalman filter over theta with its own uncertainty",
    sources={"eta": OURS, "noise": OURS, "prior_std": OURS, "process_std": OURS},
)
