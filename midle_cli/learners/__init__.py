"""Simulated human learners, batched over episodes: the zoo of learner families (docs/learners.md).

Each family turns one observed step (x_t, uH_t, u_t, x_{t+1}) into theta_{t+1} (and its own
state, where it keeps one). The paper's and the authors' rules:

- ``likelihood``: theta += eta * grad_theta log P(u_t | x_t; theta), u_t the executed command.
- ``prediction-error``: theta -= eta * grad_theta ||x^_{t+1}(theta) - x_{t+1}||^2, x^ the human's
  own prediction for their command uH_t; either gradient rule may scale its step per entry
  (``step_scale``).
- ``threshold``: either rule (``rule``), applied only when the step's norm exceeds ``epsilon``.
- ``bayes``: a posterior over a finite theta set, b'(theta) ∝ P(u_t | x_t; theta)^eta b(theta).

and the zoo's other families, none a plain gradient step on the one-step prediction error:
``decaying`` (a rate that falls with experience), ``forgetting`` (a pull back to the prior),
``huber`` (a robust loss), ``sign`` (fixed-size steps along the error's sign), ``kalman`` (an
extended Kalman filter with its own uncertainty) and ``attention`` (one entry at a time).
Every theta is projected back into the task's bounds after a step.
"""

from __future__ import annotations

from midle_cli.learners.base import Family, LearnerConfig, LearnerState, Step
from midle_cli.learners.registry import FAMILIES, GRADIENT_RULES, LEARNERS, Learner, describe, family, learner_config, paper_expects_h3_to_fail

__all__ = ["FAMILIES", "GRADIENT_RULES", "LEARNERS", "Family", "Learner", "LearnerConfig", "LearnerState", "Step", "describe", "family",
           "learner_config", "paper_expects_h3_to_fail"]
