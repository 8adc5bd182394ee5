"""The report's line figures: baselines over time, the fit curve, theta tracks, the user-study measure.

Drawn with matplotlib's object interface on the Agg canvas (no pyplot, no display). Each baseline
keeps one colour in every figure (``COLOURS``); the user study's strategies borrow the colours of
the matching baselines. Every figure comes with a caption that says exactly what is drawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from midle_cli.reporting.statistics import mean_ci
from midle_cli.reporting.tables import ASSISTANCE, EvaluationTables, FitTables

COLOURS = {
    "active-teach": "#e6550d", "oracle": "#31a354", "passive-learn": "#636363", "random": "#756bb1",
    "learning-assist": "#3182bd", "static-assist": "#8c6d31",
}
"""One colour per baseline, in every figure."""
STRATEGY_COLOURS = {"active-teaching": COLOURS["active-teach"], "no-teaching": COLOURS["passive-learn"]}
OTHER = ("#e7298a", "#66a61e", "#e6ab02", "#a6761d")
PANELS = {
    "theta_error": ("||θ_t − θ*||₂ (units of θ)", "θ error of the human"),
    "effort": ("||u_t − uH_t||₂ (command units)", "robot effort"),
    "action_optimality": ("||uH_t − u*_t||₂ (command units)", "human action optimality"),
    "task_cost": ("task cost per step (cost units)", "task cost (true objective)"),
}
FIT_LOGLIK, FIT_THETA = "#c51b7d", "#2166ac"


@dataclass(frozen=True)
class FigureFile:
    """A written figure: its path inside the report, title and caption."""

    file: str
    title: str
    caption: str


def colour(baseline: str, others: list[str] | None = None) -> str:
    """The baseline's colour; an unknown baseline gets a spare colour by its position among the unknown ones."""
    if baseline in COLOURS:
        return COLOURS[baseline]
    index = (others or [baseline]).index(baseline) if baseline in (others or []) else 0
    return OTHER[index % len(OTHER)]


def new_figure(width: float, height: float) -> Figure:
    """A figure on the Agg canvas."""
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, folder: Path, name: str, title: str, caption: str, dpi: int) -> FigureFile:
    """Write ``folder/figures/<name>.png`` and return its record."""
    out = folder / "figures"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"{name}.png", dpi=dpi, metadata={"Software": None})
    return FigureFile(f"figures/{name}.png", title, caption)


def _band(ax: Axes, t: np.ndarray, mean: np.ndarray, low: np.ndarray | None, high: np.ndarray | None, colour_: str, label: str) -> None:
    ax.plot(t, mean, color=colour_, lw=1.8, label=label)
    if low is not None and high is not None and np.isfinite(low).any():
        ax.fill_between(t, low, high, color=colour_, alpha=0.2, lw=0)


def evaluation_figure(ev: EvaluationTables, folder: Path, dpi: int) -> FigureFile:
    """Mean ± std over seeds per step of theta error, effort and (teaching) action optimality or (assistance) task cost."""
    metrics = ["theta_error", "effort", "task_cost" if ev.family == ASSISTANCE else "action_optimality"]
    fig = new_figure(4.2 * len(metrics), 3.7)
    axes = fig.subplots(1, len(metrics))
    unknown = ev.unexpected
    for ax, metric in zip(axes, metrics):
        table = ev.per_step(metric)
        for baseline in ev.present:
            rows = table.loc[baseline]
            t = rows.index.to_numpy(np.float64) * ev.dt
            std = rows["std"].to_numpy(np.float64)
            mean = rows["mean"].to_numpy(np.float64)
            _band(ax, t, mean, mean - std, mean + std, colour(baseline, unknown), baseline)
        ax.set_xlabel(f"time (s), {ev.dt:g} s per step" if ev.info.get("task", {}).get("dt") else "time step t")
        ax.set_ylabel(PANELS[metric][0])
        ax.set_title(PANELS[metric][1])
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncols=len(labels), frameon=False, fontsize=9)
    seeds = sorted({len(ev.seeds(b)) for b in ev.present})
    per_seed = ev.episodes.groupby(["baseline", "seed"]).size()
    caption = (f"{ev.family.capitalize()} baselines on {ev.task} (learner {(ev.info.get('learner') or {}).get('name', 'unknown')}, "
               f"{ev.info.get('physics') or 'linear'} physics), evaluation {ev.id}: per step, the mean (line) ± one standard "
               f"deviation (band) across {'/'.join(map(str, seeds))} seeds of each seed's mean over its "
               f"{_count(per_seed)} episodes. Panels: {', '.join(f'{PANELS[m][1]} {PANELS[m][0]}' for m in metrics)}; "
               "θ is the true learner's internal model, u* the optimal command under the true dynamics.")
    if seeds == [1]:
        caption += " One seed per baseline: no band."
    if ev.missing:
        caption += f" Missing baselines: {', '.join(ev.missing)}."
    name = "assistance" if ev.family == ASSISTANCE else "teaching"
    return save(fig, folder, name, f"{ev.family.capitalize()} baselines over time", caption, dpi)


def _count(per_seed: pd.Series) -> str:
    low, high = int(per_seed.min()), int(per_seed.max())
    return str(low) if low == high else f"{low}–{high}"


def fit_figure(fit: FitTables, folder: Path, dpi: int) -> FigureFile:
    """Log-likelihood (train, validation) and theta error (model, reference) per epoch."""
    c = fit.curve.sort_values("epoch")
    fig = new_figure(9.0, 3.4)
    left, right = fig.subplots(1, 2)
    left.plot(c["epoch"], c["train_loglik"], color=FIT_LOGLIK, lw=1.8, label="training episodes")
    left.plot(c["epoch"], c["val_loglik"], color=FIT_LOGLIK, lw=1.8, ls="--", label="validation episodes")
    for ax in (left, right):
        ax.axvline(fit.best_epoch, color="black", lw=0.8, ls=":", label=f"best epoch ({fit.best_epoch})")
        ax.set_xlabel("epoch (0 = before training)")
        ax.grid(alpha=0.3)
    left.set_ylabel("log-likelihood per step (nats)")
    left.set_title("log P(uH_t | x_t; θ^_t)")
    left.legend(frameon=False, fontsize=8)
    if fit.ground_truth:
        right.plot(c["epoch"], c["theta_error"], color=FIT_THETA, lw=1.8, label="f_phi")
        right.plot(c["epoch"], c["theta_error_reference"], color=FIT_THETA, lw=1.8, ls="--", label="reference: fitted θ^_0 held")
        right.legend(frameon=False, fontsize=8)
    else:
        right.text(0.5, 0.5, "no true θ in the demos\n(theta error not measurable)", ha="center", va="center", transform=right.transAxes)
    right.set_ylabel("mean |θ^_t − θ_t| (units of θ)")
    right.set_title("theta prediction error (validation)")
    caption = (f"Training curve of model {fit.id} ({fit.task}). Left: mean log-likelihood per step of the human's commands under "
               "the predicted θ^_t, on training (solid) and validation (dashed) episodes, per epoch. Right: mean |θ^_t − θ_t| over "
               "validation steps and θ entries for f_phi (solid) and for the reference predictor that holds the fitted θ^_0 "
               f"(dashed). Dotted: the best epoch ({fit.best_epoch}), whose weights were kept.")
    return save(fig, folder, "fit_curve", "Fit curve", caption, dpi)


def ppo_curve_figure(curves: dict[str, tuple[str, pd.DataFrame]], folder: Path, dpi: int) -> FigureFile:
    """PPO's training curve per trained baseline: mean episode return per update and its two parts."""
    fig = new_figure(9.0, 3.4)
    axes = fig.subplots(1, 3, sharex=True)
    parts = (("return_mean", "return r_R"), ("return_rest", "θ / task part"), ("return_effort", "effort part −Σ||u − uH||²"))
    for ax, (column, title) in zip(axes, parts):
        for baseline, (_, c) in curves.items():
            ax.plot(c["timesteps"], c[column], color=colour(baseline, list(curves)), lw=1.6, label=baseline)
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean per episode (reward units)")
    axes[0].legend(frameon=False, fontsize=8)
    named = ", ".join(f"{b} (policy {pid})" for b, (pid, _) in curves.items())
    caption = (f"PPO's training curves of {named}: per PPO update, the mean episode return of the update's rollout in the "
               "teaching MDP (left) and its two parts, the task's θ or cost part (middle) and the effort part (right).")
    return save(fig, folder, "ppo_curve", "PPO training curve", caption, dpi)


def theta_tracks_figure(true: list[np.ndarray], predicted: list[np.ndarray], episodes: list[int], names: list[str], fps: float,
                        note: str, folder: Path, dpi: int) -> FigureFile:
    """True theta_t (solid) vs predicted (dashed) for a few episodes: one row per theta entry, one column per episode."""
    rows, cols = len(names), len(episodes)
    fig = new_figure(3.2 * cols, 2.2 * rows + 0.4)
    axes = np.atleast_2d(fig.subplots(rows, cols, squeeze=False))
    for j, (truth, guess, episode) in enumerate(zip(true, predicted, episodes)):
        t = np.arange(len(truth)) / fps
        for i, name in enumerate(names):
            ax = axes[i, j]
            ax.plot(t, truth[:, i], color="black", lw=1.6, label="true θ_t")
            ax.plot(t, guess[:, i], color=FIT_THETA, lw=1.6, ls="--", label="predicted θ^_t")
            ax.set_title(f"episode {episode}: {name}", fontsize=9)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"{name} (units of θ)")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(frameon=False, fontsize=8)
    caption = (f"True θ_t of the simulated learner (solid black) and f_phi's prediction θ^_t from the steps before t (dashed blue), "
               f"for {cols} {note}; one row per θ entry ({', '.join(names)}), time = frame / {fps:g} fps.")
    return save(fig, folder, "theta_tracks", "True vs predicted θ_t", caption, dpi)


def user_study_figure(frames: pd.DataFrame, source: str, folder: Path, dpi: int) -> FigureFile:
    """Mean action optimality distance per time step and strategy, with 95% t-confidence bands across episodes."""
    fig = new_figure(6.0, 3.6)
    ax = fig.subplots()
    counts = []
    for strategy, group in frames.groupby("strategy"):
        by_frame = list(group.groupby("frame"))
        stats = [mean_ci(g["distance"].to_numpy()) for _, g in by_frame]
        t = np.array([float(g["time"].iloc[0]) for _, g in by_frame])
        mean = np.array([s[0] for s in stats], dtype=np.float64)
        low = np.array([np.nan if s[1] is None else s[1] for s in stats])
        high = np.array([np.nan if s[2] is None else s[2] for s in stats])
        colour_ = STRATEGY_COLOURS.get(str(strategy), OTHER[0])
        _band(ax, t, mean, low, high, colour_, str(strategy))
        counts.append(f"{strategy}: {group['episode'].nunique()} episodes")
    ax.set_xlabel("time in the episode (s)")
    ax.set_ylabel("||uH − u*||² (squared command units)")
    ax.set_title("human action optimality distance")
    ax.legend(frameon=False, fontsize=8)
    ax.grid(alpha=0.3)
    caption = (f"Human action optimality distance ||uH_t − u*_t||² per time step, u* the optimal command under the true dynamics of "
               f"each episode's condition, for demos {source}: mean over the episodes of each robot strategy (line) with its 95% "
               f"t-confidence interval (band; none where a step has a single episode). {'; '.join(counts)}.")
    return save(fig, folder, "user_study", "User study: action optimality over time", caption, dpi)
