"""The user study (paper, section 7): human action optimality distance per condition, its models and H6.

Condition convention. An episode's ``condition`` holds tokens joined by '/', '+', ',' or ';'
(e.g. ``active-teaching/bias-x``). Exactly one token is the robot strategy: ``no-teaching``
(aliases ``passive-learn``, ``passive``) or ``active-teaching`` (aliases ``active-teach``,
``teaching``). The other tokens, joined by '/', are the robot's physical dynamics (``bias-x``);
without them the dynamics is the task's recorded condition. Where a dynamics token is a condition
of the task (robot-arm: bias-x, bias-y), u* is computed under that condition's true physics.

Measure: d_t = ||uH_t - u*_t||^2 (squared command units), u* = task.optimal_action(x_t) under the
true dynamics and objective. Stage: frames in the first half of their episode (frame_index <
length / 2) are ``first``, the others ``second``. Unit of the models: the mean d over the frames of
one participant, condition and stage (a participant's demos in a condition are averaged, so they
are not counted as independent; episodes without a participant are units of their own).

Models (``midle_cli.reporting.study_models``): the repeated-measures mixed model with random
intercepts per participant and per dynamics, whose strategy x stage interaction is the test of H6
("faster"), and the paper's ANOVA (random intercept per dynamics, strategy main effect) beside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch

from midle_cli.artifacts.demos import DemosData
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.reporting.statistics import ALPHA, Check, Effect, Hypothesis, TestResult, mean_ci, number
from midle_cli.reporting.study_models import paper_anova, repeated_measures
from midle_cli.tasks import Task, TaskState, task_class
from midle_cli.teaching.study import ACTIVE, NO, parse_condition

STAGES = ("first", "second")


@dataclass(frozen=True)
class StudyFrames:
    """One row per frame of the analysed episodes, and what was left out."""

    frames: pd.DataFrame  # episode, participant, strategy, dynamics, frame, time, stage, distance
    excluded: int  # episodes whose condition names no (single) strategy
    conditions: list[str]  # every condition string found


def _task_for(values: dict[str, Any], dynamics: str) -> Task:
    record = TaskRecord.from_json(values, "demos")
    return record.build({"condition": dynamics} if dynamics in task_class(record.name).conditions else None)


def study_frames(data: DemosData) -> StudyFrames:
    """Per-frame action optimality distances of the episodes whose condition names a strategy."""
    e = data.episodes
    parsed = [parse_condition(str(c)) for c in e["condition"]]
    recorded = str(data.midle.get("task", {}).get("condition", ""))
    parts = []
    for i, (strategy, dynamics) in enumerate(parsed):
        if strategy is None:
            continue
        start, length = int(e["dataset_from_index"][i]), int(e["length"][i])
        rows = slice(start, start + length)
        frame = data.frames["frame_index"][rows].astype(np.int64)
        parts.append(pd.DataFrame({
            "episode": int(e["episode_index"][i]), "participant": str(e["participant"][i]) or f"episode-{e['episode_index'][i]}",
            "strategy": strategy, "dynamics": dynamics or recorded or "default", "frame": frame, "time": frame / data.fps,
            "stage": np.where(frame < length / 2, "first", "second"), "row": np.arange(start, start + length),
        }))
    frames = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    if len(frames):
        frames["distance"] = np.nan
        for dynamics, group in frames.groupby("dynamics"):
            task = _task_for(dict(data.midle["task"]), str(dynamics))
            frames.loc[group.index, "distance"] = _distance(task, data, group["row"].to_numpy())
    conditions = sorted({str(c) for c in e["condition"]})
    return StudyFrames(frames, sum(s is None for s, _ in parsed), conditions)


def _distance(task: Task, data: DemosData, rows: np.ndarray) -> np.ndarray:
    """||uH - u*||^2 for the given frame rows, u* optimal under the task's true model."""
    x = torch.as_tensor(data.frames["observation.state"][rows], dtype=torch.float64)
    goal = torch.as_tensor(data.frames["observation.goal"][rows], dtype=torch.float64)
    u_h = torch.as_tensor(data.frames["action"][rows], dtype=torch.float64)
    u_star = task.optimal_action(TaskState(x, torch.zeros(len(rows), dtype=torch.int64), goal))
    return (u_h - u_star).square().sum(-1).numpy()


def units(frames: pd.DataFrame) -> pd.DataFrame:
    """The ANOVA's observations: mean distance per participant, strategy, dynamics and stage."""
    keys = ["participant", "strategy", "dynamics", "stage"]
    return frames.groupby(keys, as_index=False)["distance"].mean()


def cells(unit_means: pd.DataFrame) -> list[dict[str, Any]]:
    """Mean with 95% t-interval of the unit means per strategy and stage."""
    out = []
    for (strategy, stage), group in unit_means.groupby(["strategy", "stage"]):
        mean, low, high = mean_ci(group["distance"].to_numpy())
        out.append({"strategy": strategy, "stage": stage, "mean": mean, "ci_low": low, "ci_high": high, "n": len(group)})
    return out


def h6(study: dict[str, Any] | None, source: str) -> Hypothesis:
    """H6: in the repeated-measures model, active teaching lowers the distance faster (strategy x stage, p < 0.01)."""
    h = Hypothesis("H6", "Participants taught actively become optimal teleoperators faster than those learning on their own "
                   "(user study).", source,
                   "user-study demos: repeated-measures mixed model (random intercepts per participant and per dynamics), "
                   "Wald F of the strategy x stage interaction (p < 0.01) and a negative effect: the first-to-second-stage "
                   "change of the mean distance ||uH - u*||^2 under active-teaching minus that under no-teaching; "
                   "the paper's ANOVA (strategy main effect) is reported alongside, not decided on")
    if study is None or study.get("status") != "analysed" or study.get("repeated_measures") is None:
        reason = (study or {}).get("reason") or "no demos with user-study conditions were given"
        return h.decide(reason)
    n = {c["strategy"]: 0 for c in study["cells"]}
    for c in study["cells"]:
        n[c["strategy"]] += c["n"]
    rm, paper = study["repeated_measures"], study["anova"]
    faster = _wald_test(rm, "strategy:stage", "interaction_effect", n,
                        "change first -> second stage, active-teaching minus no-teaching (-4 x the sum-coded interaction coefficient)")
    h.tests = [faster] + ([] if paper is None else [_wald_test(
        paper, "strategy", "strategy_effect", n, "active-teaching - no-teaching of the mean distance (2 x the sum-coded strategy coefficient)")])
    effect = faster.effect.estimate if faster.effect else None
    h.checks = [Check("p(strategy x stage interaction)", faster.p_value, "<", ALPHA),
                Check("effect: stage change under active-teaching - under no-teaching", effect, "<", 0.0)]
    return h.decide()


def _wald_test(fit: dict[str, Any], term: str, effect_key: str, n: dict[str, int], description: str) -> TestResult:
    """One model's Wald F of a term as a test record, labelled with its model."""
    row = next(t for t in fit["terms"] if t["term"] == term)
    e = fit[effect_key]
    effect = Effect(description, number(e["estimate"]), number(e["ci_low"]), number(e["ci_high"]))
    return TestResult(term, f"{fit['label']}: {fit['model']}: Wald F test of the {term} term (statsmodels wald_test, use_f=True)",
                      "two-sided", ACTIVE, NO, n.get(ACTIVE, 0), n.get(NO, 0), fit["n_obs"], statistic=row["F"],
                      df=row["df_denom"], p_value=row["p_value"], effect=effect)


def analyse(data: DemosData, source: str) -> tuple[dict[str, Any], StudyFrames | None]:
    """The user-study section of stats.json (status analysed or skipped with the reason) and its frames."""
    if "action" not in data.frames or "observation.goal" not in data.frames:
        return {"status": "skipped", "reason": f"{source} lacks the action or observation.goal columns"}, None
    found = study_frames(data)
    shown = ", ".join(repr(c) for c in found.conditions[:6])
    if found.frames.empty:
        reason = (f"{source} has no episode whose condition names a robot strategy (no-teaching / active-teaching); "
                  f"conditions found: {shown}")
        return {"status": "skipped", "reason": reason}, None
    means = units(found.frames)
    out: dict[str, Any] = {
        "status": "analysed", "reason": None, "demos": source, "unit": "mean distance per participant, condition and stage",
        "measure": "||uH - u*||^2", "strategies": sorted(found.frames["strategy"].unique()),
        "dynamics": sorted(found.frames["dynamics"].unique()), "episodes": int(found.frames["episode"].nunique()),
        "units": len(means), "excluded_episodes": found.excluded, "cells": cells(means), "repeated_measures": None, "anova": None,
    }
    if set(out["strategies"]) != {NO, ACTIVE}:
        out["reason"] = f"only {', '.join(out['strategies'])} present: the models need both no-teaching and active-teaching"
    elif set(means["stage"]) != set(STAGES) or len(means) <= 4:
        out["reason"] = f"{len(means)} unit(s) over stages {sorted(set(means['stage']))}: too few to fit strategy x stage"
    else:
        failed = []
        for key, model in (("repeated_measures", repeated_measures), ("anova", paper_anova)):
            try:
                out[key] = model(means)
            except (np.linalg.LinAlgError, ValueError) as exc:  # each model alone: the paper's ANOVA failing leaves H6 decidable
                failed.append(f"the {'repeated-measures model' if key == 'repeated_measures' else 'paper ANOVA'} could not be "
                              f"fitted ({type(exc).__name__}: {exc})")
        out["reason"] = "; ".join(failed) or None
    return out, found
