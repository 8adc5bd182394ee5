"""theta^_t of real participants: f_phi's estimate per participant and condition, and the fit's quality per episode.

For every episode of the demos, f_phi predicts theta^_t from the steps before t (as `midle predict`
does) and scores log P(uH_t | x_t; theta^_t). The reference is a constant-theta model of the same
task: the best of three constants (the mean of every theta^_t, the task's theta_0, its theta*),
chosen by the mean log-likelihood over all frames. An episode whose mean log-likelihood per step
under f_phi is below the reference's is flagged: there, modelling the human as learning fits
worse than a human who does not learn, a sign of a wrong task or a poor model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from midle_cli.artifacts.demos import DemosData
from midle_cli.model import FPhi, pad_episodes, score, spread
from midle_cli.model.trust import assess
from midle_cli.reporting.figures import OTHER, FigureFile, new_figure, save
from midle_cli.tasks import Task, checks

NAMES = {"x": "observation.state", "u_h": "action", "x_next": "observation.next_state", "goal": "observation.goal"}
LINESTYLES = ("-", "--", ":", "-.")


def predictions(data: DemosData, model: FPhi, task: Task, heldout: list[int] | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, Any]]:
    """theta^_t (N, d), log P(uH_t | x_t; theta^_t) (N,), for an ensemble its members' std of theta^_t (N, d), and the trust
    block of theta^ on these demos (``heldout``: positions of episodes the model did not see; None: all)."""
    lengths = [int(k) for k in data.episodes["length"]]
    seq = pad_episodes({k: data.frames[c] for k, c in NAMES.items()}, lengths)
    executed = pad_episodes({k: data.frames["action.executed"] for k in NAMES}, lengths).u_h
    with torch.no_grad():
        found = score(model, task, seq)
        trust = assess(task, model, seq, executed=executed, heldout=heldout, scores=found).as_json()
        members = None
        if model.size > 1:  # how much the members disagree about each theta^_t
            steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
            members = spread(model.member_thetas(steps)[:, :, :-1])[seq.mask].numpy()
    return found.theta[seq.mask].numpy(), found.loglik[seq.mask].numpy(), members, trust


def analyse(
    data: DemosData, aid: str, model: FPhi, meta: dict[str, Any], task: Task, heldout: list[int] | None = None,
) -> tuple[dict[str, Any], np.ndarray, np.ndarray | None]:
    """The participants part of stats.json (with the trust block of theta^ on these demos), theta^_t per frame and the ensemble
    members' std per frame (for the figure)."""
    theta_hat, loglik, members, trust = predictions(data, model, task, heldout)
    f = data.frames
    constant, reference, chosen = checks.constant_reference(task, f["observation.state"], f["observation.goal"], f["action"], theta_hat)
    lengths = [int(k) for k in data.episodes["length"]]
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    episodes = []
    for e, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        model_ll, const_ll = float(loglik[a:b].mean()), float(reference[a:b].mean())
        episodes.append({"episode": int(data.episodes["episode_index"][e]), "participant": str(data.episodes["participant"][e]),
                         "condition": str(data.episodes["condition"][e]), "frames": int(b - a), "loglik_per_step": model_ll,
                         "constant_loglik_per_step": const_ll, "worse_than_constant": model_ll < const_ll,
                         "theta_hat_first": theta_hat[a].tolist(), "theta_hat_last": theta_hat[b - 1].tolist()})
    stats = {"demos": aid, "theta_names": list(task.layout.names), "constant_theta": constant, "constant_theta_is": chosen,
             "loglik_per_step": float(loglik.mean()), "constant_loglik_per_step": float(reference.mean()),
             "flagged": sum(e["worse_than_constant"] for e in episodes), "episodes": episodes,
             "participants": sorted({e["participant"] for e in episodes}),
             "ensemble": model.size,
             "theta_hat_std_mean": None if members is None else members.mean(0).tolist(), "trust": trust,
             "theta_low": list(task.layout.low), "theta_high": list(task.layout.high)}
    return stats, theta_hat, members


def _reached(lengths: list[int]) -> int:
    """Steps a group's curve covers: as far as at least half of its episodes (``lengths``, sorted) run."""
    return lengths[(len(lengths) - 1) // 2] if len(lengths) > 2 else lengths[0]


def figure(
    stats: dict[str, Any], theta_hat: np.ndarray, data: DemosData, folder: Path, dpi: int, members: np.ndarray | None = None,
) -> FigureFile:
    """theta^_t over time per participant (colour) and condition (line style): mean across episodes and a band of +-1 std.

    With ``members`` (an ensemble's std of theta^_t per frame, (N, d)) a hatched band of +-1 members' std
    (their mean over the group's episodes) shows how sure the fit is of the curve.
    """
    names = stats["theta_names"]
    fig = new_figure(6.4, 2.2 * len(names) + 0.6)
    axes = np.atleast_1d(fig.subplots(len(names), 1, squeeze=False)[:, 0])
    lengths = [int(k) for k in data.episodes["length"]]
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    conditions = sorted({e["condition"] for e in stats["episodes"]})
    groups: dict[tuple[str, str], list[int]] = {}
    for e, row in enumerate(stats["episodes"]):
        groups.setdefault((row["participant"], row["condition"]), []).append(e)
    low, high = np.asarray(stats.get("theta_low", [-np.inf] * len(names))), np.asarray(stats.get("theta_high", [np.inf] * len(names)))
    cut = []
    for (who, cond), rows in sorted(groups.items()):
        tracks = [theta_hat[bounds[e] : bounds[e + 1]] for e in rows]
        T = _reached(sorted(len(t) for t in tracks))
        if T < max(len(t) for t in tracks):
            cut.append(f"{who or '(no participant)'} {cond}".strip() + f" at {T / data.fps:.3g} s of {max(len(t) for t in tracks) / data.fps:.3g} s")
        stack = np.stack([t[:T] for t in tracks if len(t) >= T])  # (episodes, T, d): those that reached T steps
        disagree = None if members is None else np.stack([members[bounds[e] : bounds[e] + T] for e in rows
                                                          if lengths[e] >= T]).mean(0)  # (T, d)
        time = np.arange(T) / data.fps
        colour_ = OTHER[sorted(stats["participants"]).index(who) % len(OTHER)] if who else "#444444"
        style = LINESTYLES[conditions.index(cond) % len(LINESTYLES)]
        for i, ax in enumerate(axes):
            mean, std = stack[:, :, i].mean(0), stack[:, :, i].std(0)
            ax.plot(time, mean, color=colour_, ls=style, lw=1.6, label=f"{who or '(no participant)'} {cond}".strip() if i == 0 else None)
            if len(stack) > 1:  # the band stays inside theta's bounds, as theta^ does
                ax.fill_between(time, np.clip(mean - std, low[i], high[i]), np.clip(mean + std, low[i], high[i]), color=colour_,
                                alpha=0.15, lw=0)
            if disagree is not None:
                ax.fill_between(time, np.clip(mean - disagree[:, i], low[i], high[i]), np.clip(mean + disagree[:, i], low[i], high[i]),
                                facecolor="none", edgecolor=colour_, hatch="///", lw=0, alpha=0.6)
    for ax, name in zip(axes, names):
        ax.set_ylabel(f"θ^ {name}")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time in episode (s)")
    axes[0].legend(frameon=False, fontsize=7, ncol=2)
    caption = (f"f_phi's estimate θ^_t of each participant's internal model ({', '.join(names)}) over the episode, from the steps "
               f"before t: mean across that participant's episodes in a condition (colour: participant, line style: condition), "
               f"band ±1 std across those episodes, demos {stats['demos']}; {stats['flagged']} of {len(stats['episodes'])} "
               f"episodes fit worse than a constant θ ({stats['constant_theta_is']}); the band is clipped to θ's bounds.")
    if cut:
        caption += (f" A curve ends where half of its group's episodes have ended (mean and band of the episodes that last that long): "
                    f"{'; '.join(cut[:8])}{' ...' if len(cut) > 8 else ''}.")
    if members is not None:
        caption += (f" Hatched: ±1 std of the {stats['ensemble']} ensemble members' θ^_t around the mean (the members' "
                    "disagreement, averaged over the group's episodes).")
    return save(fig, folder, "participants_theta", "θ^_t per participant", caption, dpi)
