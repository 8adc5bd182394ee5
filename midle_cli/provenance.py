"""Where each default constant comes from: the paper, the authors' later code, or our choice.

`midle config show` prints the source beside every value. The tables restate, one word per
constant, what the task modules' docstrings argue at length; a test checks that every field
of every task and stage config has exactly one entry here (a learner's are on its record in midle_cli.learners).
"""

from __future__ import annotations

import json
from typing import Any

from midle_cli.sources import LATER, OURS, PAPER, SOURCES

__all__ = ["LATER", "OURS", "PAPER", "SOURCES", "notes", "of", "source"]

_TASK_COMMON = {"steps": OURS, "dt": OURS, "beta": OURS, "condition": OURS, "assist_scale": OURS, "action_bound": OURS,
                "demo_theta0_spread": OURS, "demo_gain": OURS}

TASKS: dict[str, dict[str, str]] = {
    "lunar-lander": {
        **_TASK_COMMON, "steps": LATER, "dt": LATER, "learned": LATER, "A": PAPER, "B_star": PAPER, "B_0": LATER, "Q": LATER,
        "R": OURS, "x0_low": LATER, "x0_high": LATER, "demo_x0_low": OURS, "demo_x0_high": OURS,
    },
    "robot-arm": {
        **_TASK_COMMON, "condition": PAPER, "B_star": PAPER, "bias": PAPER, "theta_0": OURS, "R": OURS, "centre": OURS, "radius": OURS,
        "goal_tolerance": OURS, "start_spread": OURS, "demo_spread": OURS, "theta_low": OURS, "theta_high": OURS,
    },
    "goal-influence": {
        **_TASK_COMMON, "trays": OURS, "empty_tray": OURS, "theta_0": OURS, "B": PAPER, "R": OURS, "x0": OURS, "start_spread": OURS,
        "demo_spread": OURS,
    },
    "preference-influence": {
        **_TASK_COMMON, "theta_star": LATER, "theta_0": PAPER, "B": PAPER, "R": OURS, "goals": OURS, "reach_steps": OURS, "x0": OURS,
        "start_spread": OURS,
        "demo_spread": OURS, "theta_low": OURS, "theta_high": OURS, "bayes_grid": OURS, "bayes_prior_width": OURS,
    },
    # a task file's robot: its defaults are the robot arm in linear form, so they share the arm's sources
    "linear": {
        **_TASK_COMMON, "label": OURS, "state_names": OURS, "state_units": OURS, "command_names": OURS, "command_units": OURS,
        "A": PAPER, "B": PAPER, "w": PAPER, "Q": OURS, "R": OURS, "theta": PAPER, "theta_low": OURS, "theta_high": OURS,
        "theta_0": OURS, "goals": PAPER, "goal_tolerance": OURS, "demo_centre": OURS, "demo_spread": OURS, "start": OURS,
        "start_spread": OURS, "learner": LATER, "eta": OURS, "eta_likelihood": OURS, "epsilon": OURS, "step_scale": OURS,
    },
}
"""Per task: the source of each of its constants."""


STAGES: dict[str, dict[str, str]] = {
    "simulate": {"task": OURS, "episodes": PAPER, "seed": OURS, "alpha": PAPER, "physics": OURS, "robot": OURS, "conditions": OURS,
                 "participants": PAPER, "trials": PAPER},
    "ingest": {"task": OURS, "format": OURS, "mapping": OURS, "fps": OURS, "participant": OURS, "condition": OURS, "alpha": PAPER,
               "max_gap": OURS, "on_gap": OURS, "time_order": OURS, "out_of_range": OURS, "min_frames": OURS, "assets": OURS,
               "max_rows": OURS, "episodes": OURS},
    "fit": {"task": OURS, "epochs": PAPER, "seed": OURS, "lr": OURS, "batch_size": OURS, "patience": OURS, "val_fraction": OURS,
            "device": OURS, "d_model": OURS, "n_heads": OURS, "n_layers": OURS, "d_ff": OURS, "encoder_hidden": OURS,
            "episodes_where": OURS, "ood_quantile": OURS, "response_episodes": OURS, "response_robot": OURS, "ensemble": OURS,
            "arch": OURS, "candidates": OURS, "confidence": OURS, "confidence_floor": OURS, "start": OURS},
    "teach": {"baseline": PAPER, "task": OURS, "timesteps": LATER, "n_envs": OURS, "seed": OURS, "alpha": PAPER, "n_steps": OURS,
              "batch_size": OURS, "n_epochs": OURS, "learning_rate": OURS, "gamma": OURS, "ent_coef": OURS, "net_arch": OURS,
              "planner": PAPER, "mpc": OURS, "warm_start": OURS, "warm_start_episodes": OURS, "warm_start_epochs": OURS,
              "warm_start_std": OURS, "belief": OURS, "oracle_seeds": OURS},
    "teach.mpc": {"horizon": OURS, "iterations": OURS, "method": OURS, "step_size": OURS, "samples": OURS, "elites": OURS,
                  "effort_weight": OURS, "discount": OURS, "warm_start": OURS, "seed": OURS, "warm_iterations": OURS, "tolerance": OURS,
                  "ahead": OURS},
    "evaluate": {"task": OURS, "learner": OURS, "seeds": OURS, "seed": OURS, "episodes": OURS, "alpha": PAPER, "physics": OURS,
                 "random_scale": OURS, "people": OURS, "streams": OURS, "backend": OURS, "scheduler": OURS, "workers": OURS,
                 "connect_timeout": OURS},
    "report": {"formats": OURS, "episodes": OURS, "trajectories": OURS, "strip": OURS, "dpi": OURS},
}
"""Per stage: the source of each setting's default."""


def source(section: str, key: str, task: str | None = None, learner: str | None = None) -> str | None:
    """The source of one resolved setting (``section.key``), or None for a key no table knows (a bug the tests catch)."""
    if section == "task":
        return PAPER if key == "name" and task in TASKS else TASKS.get(task or "", {}).get(key)
    if section == "learner":
        return _learner_source(key, learner)
    return STAGES.get(section, {}).get(key)


def _learner_source(key: str, learner: str | None) -> str | None:
    """The source of a learner's rule (key ``name``) or of one of its settings, from the learner zoo's record."""
    from midle_cli.learners import FAMILIES  # the learners import this module's words; they load only when asked

    record = FAMILIES.get(learner or "")
    if record is None:
        return None
    return record.origin if key == "name" else record.sources.get(key)


def of(values: dict[str, Any], task: str | None, learner: str | None, prefix: str = "") -> dict[str, Any]:
    """{section: {key: source}} for resolved settings shaped like ``midle config show --json``'s sections (tables nested alike)."""
    out: dict[str, Any] = {}
    for section, table in values.items():
        name = f"{prefix}{section}"
        out[section] = {key: of({key: value}, task, learner, f"{name}.")[key] if isinstance(value, dict)
                        else source(name, key, task, learner) for key, value in table.items()}
    return out


def notes(values: dict[str, Any], defaults: dict[str, Any], task: str | None, learner: str | None) -> dict[str, dict[str, str]]:
    """{section: {key: comment}}: the source of a default, or what a changed value replaced and where that came from.

    A table inside a section (``teach.mpc``) gets its own entry under its dotted name.
    """
    out: dict[str, dict[str, str]] = {}
    for section, table in values.items():
        out[section] = {}
        for key, value in table.items():
            if isinstance(value, dict):
                out.update(notes({f"{section}.{key}": value}, {f"{section}.{key}": defaults.get(section, {}).get(key, {})}, task, learner))
                continue
            origin = source(section, key, task, learner) or "unknown"
            default = defaults.get(section, {}).get(key, value)
            out[section][key] = origin if value == default else f"changed; default {json.dumps(default)} ({origin})"
    return out
