"""The report's inputs as tables: an evaluation (steps and episodes) and a fitted model's curve.

An evaluation's task fixes its family (teaching or assistance) and so the baselines the report
expects; baselines that are absent are named, unknown ones are kept and named too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from midle_cli.teaching import baselines
from midle_cli.teaching.baselines import ASSISTANCE, TEACHING

FAMILY_TASKS = {TEACHING: ("lunar-lander", "robot-arm"), ASSISTANCE: ("goal-influence", "preference-influence")}
BASELINES = {f: tuple(b.name for b in baselines.BASELINES.values() if f in b.families) for f in (TEACHING, ASSISTANCE)}
"""Baselines of each family, in the order the report shows them (the registry's, teaching/baselines.py)."""
EPISODE_METRICS = ("theta_error_auc", "final_theta_error", "effort_first_quarter", "effort_last_quarter", "task_cost_total", "return")
"""Columns of episodes.parquet summarised per baseline."""


def family_of(task: str | None, baselines: list[str]) -> str:
    """teaching or assistance: from the task name, else from which baselines are present."""
    for family, tasks in FAMILY_TASKS.items():
        if task in tasks:
            return family
    return ASSISTANCE if {"learning-assist", "static-assist"} & set(baselines) else TEACHING


@dataclass(frozen=True)
class EvaluationTables:
    """An evaluation artifact as pandas tables (steps long, one row per baseline/seed/episode/t)."""

    id: str
    steps: pd.DataFrame
    episodes: pd.DataFrame
    info: dict[str, Any]

    @property
    def task(self) -> str | None:
        """The task's name from info.json."""
        name = self.info.get("task", {}).get("name")
        return str(name) if name is not None else None

    @property
    def present(self) -> list[str]:
        """Baselines found in episodes.parquet, expected ones first in the family's order."""
        found = set(self.episodes["baseline"].astype(str))
        order = [b for b in BASELINES[self.family] if b in found]
        return order + sorted(found - set(order))

    @property
    def family(self) -> str:
        """teaching or assistance."""
        return family_of(self.task, sorted(set(self.episodes["baseline"].astype(str))))

    @property
    def missing(self) -> list[str]:
        """Expected baselines of the family that are absent."""
        found = set(self.episodes["baseline"].astype(str))
        return [b for b in BASELINES[self.family] if b not in found]

    @property
    def unexpected(self) -> list[str]:
        """Baselines present that the family does not define."""
        return [b for b in self.present if b not in BASELINES[self.family]]

    @property
    def dt(self) -> float:
        """Seconds per step (info.json task.dt; 1 when unknown, then the time axis is in steps)."""
        return float(self.info.get("task", {}).get("dt") or 1.0)

    def seeds(self, baseline: str) -> list[int]:
        """The evaluation seeds of a baseline, sorted."""
        return sorted(int(s) for s in self.episodes.loc[self.episodes["baseline"] == baseline, "seed"].unique())

    def per_seed(self, baseline: str, metric: str) -> pd.Series:
        """Mean over episodes of an episodes.parquet column, one value per seed (index: seed, sorted)."""
        rows = self.episodes[self.episodes["baseline"] == baseline]
        return rows.groupby("seed")[metric].mean().sort_index()

    def per_step(self, metric: str) -> pd.DataFrame:
        """Per baseline and t: mean and std over seeds of the per-seed mean over episodes (columns mean, std, seeds)."""
        by_seed = self.steps.groupby(["baseline", "seed", "t"])[metric].mean()
        out = by_seed.groupby(["baseline", "t"]).agg(["mean", "std", "count"])
        return out.rename(columns={"count": "seeds"})

    def summary(self) -> list[dict[str, Any]]:
        """Per baseline: seeds, episodes, and mean / std over seeds of each per-seed episode metric."""
        rows = []
        for baseline in self.present:
            metrics = {}
            for metric in EPISODE_METRICS:
                values = self.per_seed(baseline, metric).to_numpy(dtype=np.float64)
                std = float(values.std(ddof=1)) if len(values) > 1 else None
                metrics[metric] = {"mean": _finite(values.mean()), "std": _finite(std)}
            episodes = int((self.episodes["baseline"] == baseline).sum())
            rows.append({"baseline": baseline, "seeds": len(self.seeds(baseline)), "episodes": episodes, "metrics": metrics})
        return rows

    def consistency(self) -> list[str]:
        """Disagreements between episodes.parquet and the sums of steps.parquet, one line per column."""
        grouped = self.steps.sort_values("t").groupby(["baseline", "seed", "episode"])
        recomputed = pd.DataFrame({
            "theta_error_auc": grouped["theta_error"].sum(), "task_cost_total": grouped["task_cost"].sum(),
            "return": grouped["reward"].sum(), "final_theta_error": grouped["theta_error"].last(),
        })
        keys = ["baseline", "seed", "episode"]
        joined = self.episodes.merge(recomputed.reset_index(), on=keys, how="inner", suffixes=("", "_steps"))
        notes = []
        for column in recomputed.columns:
            a, b = joined[column].to_numpy(np.float64), joined[f"{column}_steps"].to_numpy(np.float64)
            bad = ~np.isclose(a, b, rtol=1e-6, atol=1e-9, equal_nan=True)
            if bad.any():
                notes.append(f"episodes.parquet {column} disagrees with steps.parquet for {int(bad.sum())} of {len(a)} episodes "
                             f"(largest difference {np.nanmax(np.abs(a - b)):.3g}); the statistics use episodes.parquet")
        return notes


def _finite(value: float | None) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


@dataclass(frozen=True)
class FitTables:
    """A model artifact's training curve and validation scores."""

    id: str
    task: str
    curve: pd.DataFrame  # epoch, train_loglik, val_loglik, theta_error, theta_error_reference
    validation: pd.DataFrame  # episode_index, participant, loglik_per_step, theta_error, theta_error_reference
    best_epoch: int
    response: dict[str, Any] | None = None  # model.json "response": robot, episodes, slope and correlation per theta entry
    ensemble: dict[str, Any] | None = None  # model.json "ensemble": members, seeds, best epochs, disagreement per theta entry
    selection: dict[str, Any] | None = None  # model.json "selection" (fit.arch=auto): every candidate's row, the choice, the reason

    @property
    def ground_truth(self) -> bool:
        """Whether the validation demos carried the true theta (theta errors are not NaN)."""
        return bool(self.validation["theta_error"].notna().any())

    def summary(self) -> dict[str, Any]:
        """Epochs, best epoch, validation log-likelihood and theta errors at epoch 0 and the best epoch."""
        c = self.curve.set_index("epoch")
        first, best = c.index.min(), self.best_epoch if self.best_epoch in c.index else c["val_loglik"].idxmax()
        return {
            "id": self.id, "task": self.task, "epochs": int(c.index.max()), "best_epoch": int(best),
            "val_loglik_epoch0": _finite(c.at[first, "val_loglik"]), "val_loglik_best": _finite(c.at[best, "val_loglik"]),
            "theta_error_epoch0": _finite(c.at[first, "theta_error"]), "theta_error_best": _finite(c.at[best, "theta_error"]),
            "theta_error_reference_best": _finite(c.at[best, "theta_error_reference"]),
            "validation_episodes": len(self.validation),
            "response": self.response,
        } | ({"ensemble": self.ensemble} if self.ensemble else {}) | ({"selection": self.selection} if self.selection else {})
