"""Batched, differentiable linear-quadratic core: the DARE and the human's LQ Boltzmann policy."""

from midle_cli.lq.dare import solve_dare
from midle_cli.lq.likelihood import boltzmann_log_likelihood, scaled_boltzmann_log_likelihood
from midle_cli.lq.policy import LQModel, LQSolution, log_likelihood, optimal_action, sample_action, solve

__all__ = [
    "LQModel", "LQSolution", "boltzmann_log_likelihood", "log_likelihood", "optimal_action", "sample_action",
    "scaled_boltzmann_log_likelihood", "solve", "solve_dare",
]
