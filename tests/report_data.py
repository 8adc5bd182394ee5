"""Evaluation and demos artifacts for the report tests, written the way users' stores hold them.

Two kinds of evaluation:

- ``rollout_evaluation``: every baseline rolled out against the project's true simulated learner
  (rollout.py) with simple robots of this file: Passive Learn does nothing, Random draws the demos'
  random correction, Oracle / Learning Assist pick, each step, the correction that most reduces
  the next ||theta - theta*||^2 (plus an effort penalty) under the true learner's update, and
  Active Teach does the same under a mis-specified learner (a wrong step size), as a fitted model
  would; Static Assist pushes toward the optimal command as if the human never learned.
- ``table_evaluation``: per-step curves with set levels per baseline, so a test can make a
  hypothesis hold or fail on purpose.

Both derive episodes.parquet from steps.parquet in one place (``episode_table``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from midle_cli.artifacts import Store, evaluation_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.coercion import build_task
from midle_cli.learners import Learner, learner_config
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import Task, TaskState

TEACHING = ("active-teach", "oracle", "passive-learn", "random")
ASSISTANCE = ("learning-assist", "oracle", "static-assist", "random")
VECTORS = ("theta", "theta_hat", "x", "goal", "u_h", "u")


def quarter(steps: int) -> int:
    """Steps in a quarter of an episode (at least one)."""
    return max(1, steps // 4)


def episode_table(steps: pd.DataFrame) -> pd.DataFrame:
    """episodes.parquet columns from steps.parquet (sums over t; quarters of floor(T / 4) steps)."""
    rows = []
    for (baseline, seed, episode), g in steps.sort_values("t").groupby(["baseline", "seed", "episode"], sort=True):
        q = quarter(len(g))
        effort = g["effort"].to_numpy()
        rows.append({"baseline": baseline, "seed": seed, "episode": episode, "theta_error_auc": g["theta_error"].sum(),
                     "effort_first_quarter": effort[:q].mean(), "effort_last_quarter": effort[-q:].mean(),
                     "task_cost_total": g["task_cost"].sum(), "return": g["reward"].sum(),
                     "final_theta_error": g["theta_error"].iloc[-1]})
    return pd.DataFrame(rows)


def publish_evaluation(store: Path, steps: pd.DataFrame, info: dict[str, Any], episodes: pd.DataFrame | None = None,
                       tag: str = "") -> str:
    """Write an evaluation artifact with evaluation_io and publish it; returns its id."""
    st = Store(store)
    episodes = episode_table(steps) if episodes is None else episodes
    config = {"evaluate": {"tag": tag, "rows": len(steps), "baselines": sorted(set(steps["baseline"])),
                           "checksum": float(steps["theta_error"].sum())}}
    aid = artifact_id("evaluation", "evaluate", config, [], [])
    columns = {c: steps[c].tolist() if c not in VECTORS else np.stack(steps[c].to_numpy()) for c in steps.columns}
    with st.writer("evaluation", aid) as folder:
        evaluation_io.write(folder, columns, {c: episodes[c].tolist() for c in episodes.columns}, info)
        st.publish(folder, kind="evaluation", id=aid, stage="evaluate", config=config, inputs=[], seed=0)
    return aid


class PassiveRobot:
    """Never intervenes (Passive Learn)."""

    def act(self, t: int, state: TaskState, u_h: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(u_h)

    def observe(self, state: TaskState, u_h: torch.Tensor, u: torch.Tensor, next_state: TaskState) -> None:
        return None

    def belief(self) -> torch.Tensor | None:
        return None


class StaticAssist(PassiveRobot):
    """Pushes the command toward the optimal one, as if the human's internal model never changed."""

    def __init__(self, task: Task, gain: float = 0.4):
        self.task, self.gain = task, gain

    def act(self, t: int, state: TaskState, u_h: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        a = self.gain * (self.task.optimal_action(state) - u_h)
        return a.clamp(-self.task.action_bound, self.task.action_bound)


class Lookahead(PassiveRobot):
    """Each step, the correction among a few candidates that minimises next ||theta - theta*||^2 + w ||alpha a||^2."""

    def __init__(self, task: Task, learner: Learner, theta0: torch.Tensor, alpha: float, effort_weight: float):
        self.task, self.learner, self.alpha, self.w = task, learner, alpha, effort_weight
        self.ls = learner.init(theta0)
        self.target = task.tensor(task.theta_star)

    def _candidates(self, u_h: torch.Tensor) -> list[torch.Tensor]:
        bound = self.task.action_bound
        out = [torch.zeros_like(u_h)] + [s * u_h for s in (-1.0, -0.5, 0.5, 1.0)]
        for j in range(u_h.shape[1]):
            for s in (-1.0, 1.0):
                a = torch.zeros_like(u_h)
                a[:, j] = s * bound
                out.append(a)
        return [a.clamp(-bound, bound) for a in out]

    def act(self, t: int, state: TaskState, u_h: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        candidates = self._candidates(u_h)
        costs = []
        for a in candidates:
            u = u_h + self.alpha * a
            nxt = self.learner.update(self.ls, state, u_h, u, self.task.next_state(state, u))
            costs.append((nxt.theta - self.target).square().sum(-1) + self.w * (self.alpha * a).square().sum(-1))
        best = torch.stack(costs).argmin(0)  # (E,)
        return torch.stack(candidates)[best, torch.arange(u_h.shape[0])]

    def observe(self, state: TaskState, u_h: torch.Tensor, u: torch.Tensor, next_state: TaskState) -> None:
        self.ls = self.learner.update(self.ls, state, u_h, u, next_state.x)

    def belief(self) -> torch.Tensor | None:
        return self.ls.theta


def _robot(baseline: str, task: Task, learner_cfg: Any, theta0: torch.Tensor, gen: torch.Generator, alpha: float) -> Any:
    if baseline == "passive-learn":
        return PassiveRobot()
    if baseline == "random":
        return RandomCorrection(task, task.assist_scale, gen)
    if baseline == "static-assist":
        return StaticAssist(task)
    believed = dataclasses.replace(learner_cfg, eta=learner_cfg.eta * 0.6) if baseline == "active-teach" else learner_cfg
    return Lookahead(task, Learner(task, believed), theta0, alpha, effort_weight=0.05)


def _steps_of(traj: Any, task: Task, baseline: str, seeds: int, episodes: int) -> pd.DataFrame:
    E, T = traj.x.shape[:2]
    flat = lambda v: v.reshape(E * T, *v.shape[2:])  # noqa: E731
    state = TaskState(flat(traj.x), flat(traj.phase), flat(traj.goal))
    u_star = task.optimal_action(state)
    theta_star = task.tensor(task.theta_star)
    rows = {
        "baseline": [baseline] * (E * T), "seed": np.repeat(np.arange(E) // episodes, T), "episode": np.repeat(np.arange(E) % episodes, T),
        "t": np.tile(np.arange(T), E), "theta_error": (flat(traj.theta) - theta_star).norm(dim=-1).numpy(),
        "effort": (flat(traj.u) - flat(traj.u_h)).norm(dim=-1).numpy(),
        "action_optimality": (flat(traj.u_h) - u_star).norm(dim=-1).numpy(),
        "task_cost": task.task_cost(state, flat(traj.u)).numpy(),
        "reward": task.robot_reward(flat(traj.theta), state, flat(traj.u), flat(traj.u_h)).numpy(),
    }
    for name, key in (("theta", "theta"), ("theta_hat", "theta_hat"), ("x", "x"), ("goal", "goal"), ("u_h", "u_h"), ("u", "u")):
        rows[name] = list(flat(getattr(traj, key)).numpy())
    return pd.DataFrame(rows)


def rollout_evaluation(task_name: str, seeds: int, episodes: int, steps: int | None = None, baselines: tuple[str, ...] | None = None,
                       alpha: float = 0.5, learner: str | None = None) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Steps of every baseline against the true learner, seeds x episodes each; and info.json."""
    task = build_task(task_name, {} if steps is None else {"steps": steps})
    learner_cfg = learner_config(task, learner)
    family = ASSISTANCE if task_name in ("goal-influence", "preference-influence") else TEACHING
    parts = []
    with torch.no_grad():
        for k, baseline in enumerate(baselines or family):
            gen = torch.Generator().manual_seed(1000 + k)
            state, theta0 = task.initial(seeds * episodes, gen, demo=False)
            robot = _robot(baseline, task, learner_cfg, theta0, gen, alpha)
            traj = rollout(task, Learner(task, learner_cfg), robot, state, theta0, task.steps, alpha, gen)
            parts.append(_steps_of(traj, task, baseline, seeds, episodes))
    info = {"task": TaskRecord.of(task).to_json(), "learner": dataclasses.asdict(learner_cfg),
            "physics": "linear", "steps": task.steps, "theta_names": list(task.layout.names), "baselines": list(baselines or family),
            "policies": {}}
    return pd.concat(parts, ignore_index=True), info


def table_evaluation(levels: dict[str, float], seeds: int, episodes: int = 2, steps: int = 12, spread: float = 0.1,
                     effort_decay: dict[str, bool] | None = None, cost: dict[str, float] | None = None, task: str = "lunar-lander",
                     seed: int = 0) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Curves theta_error = level * (1 + spread z) * exp(-t / 4) per baseline; effort decaying or flat; cost levels."""
    rng = np.random.default_rng(seed)
    rows = []
    for baseline, level in levels.items():
        for s in range(seeds):
            scale = level * (1 + spread * rng.standard_normal())
            for e in range(episodes):
                t = np.arange(steps)
                err = scale * np.exp(-t / 4.0) * (1 + 0.01 * rng.standard_normal(steps))
                decays = (effort_decay or {}).get(baseline, True)
                effort = (0.5 * np.exp(-t / 2.0) if decays else np.full(steps, 0.3)) * (1 + 0.05 * rng.standard_normal(steps))
                c = (cost or {}).get(baseline, 1.0) * (1 + spread * rng.standard_normal()) * np.exp(-t / 6.0)
                for i in range(steps):
                    rows.append({"baseline": baseline, "seed": s, "episode": e, "t": i, "theta_error": err[i], "effort": effort[i],
                                 "action_optimality": 0.5 * err[i], "task_cost": c[i], "reward": -err[i] ** 2 - effort[i] ** 2,
                                 "theta": [err[i]], "theta_hat": [np.nan], "x": [0.1 * i, 0.0, 0.2], "goal": [0.0, 0.0, 0.2],
                                 "u_h": [0.0], "u": [effort[i]]})
    info = {"task": {"name": task, "dt": 0.2, "steps": steps}, "learner": {"name": "prediction-error"}, "physics": "linear",
            "steps": steps, "theta_names": ["B_omega"], "baselines": list(levels), "policies": {}}
    return pd.DataFrame(rows), info


def study_demos(store: Path, effect: float, participants: int = 8, steps: int = 30, seed: int = 0,
                conditions: bool = True) -> tuple[str, np.ndarray]:
    """Robot-arm demos of a two-strategy x two-dynamics study with uH = u* + noise; returns the demos id and ||noise||^2.

    Each participant does both strategies, on opposite dynamics (counterbalanced). The noise's standard
    deviation is 0.06 in the first half of an episode and 20% lower in the second, lower again by
    70% x ``effect`` under active-teaching (0: no difference): a strategy x stage effect ("faster").
    ||uH - u*||^2 is known exactly: the squared noise, returned frame by frame in the demos' order.
    """
    rng = np.random.default_rng(seed)
    base = build_task("robot-arm", {"steps": steps})
    plan = [(p, s, ("bias-x", "bias-y")[(p + (s == "active-teaching")) % 2]) for p in range(participants)
            for s in ("no-teaching", "active-teaching")]
    E = len(plan)
    out = {k: np.zeros((E, steps, 3)) for k in ("x", "x_next", "goal", "u_h")}
    noise2 = np.zeros((E, steps))
    for dynamics in ("bias-x", "bias-y"):
        idx = np.array([i for i, (_, _, d) in enumerate(plan) if d == dynamics])
        task = base.replace(condition=dynamics)
        drop = np.array([0.2 + 0.7 * effect * (plan[i][1] == "active-teaching") for i in idx])
        x = torch.tensor(np.column_stack([0.35 + 0.02 * rng.standard_normal(len(idx)), np.zeros(len(idx)), np.full(len(idx), 0.2)]))
        state = TaskState(x, torch.zeros(len(idx), dtype=torch.int64), task.goals()[torch.zeros(len(idx), dtype=torch.int64)])
        for t in range(steps):
            noise = rng.normal(0.0, 1.0, (len(idx), 3)) * (0.06 * (1.0 - drop * (t >= steps / 2)))[:, None]
            u_h = task.optimal_action(state) + torch.tensor(noise)
            nxt = task.step(state, u_h)
            for key, value in (("x", state.x), ("x_next", nxt.x), ("goal", state.goal), ("u_h", u_h)):
                out[key][idx, t] = value.numpy()
            noise2[idx, t] = (noise**2).sum(-1)
            state = nxt
    frames = {k: list(v.reshape(E * steps, 3)) for k, v in out.items()}
    episodes = {"participant": [f"p{p:02d}" for p, _, _ in plan], "length": [steps] * E,
                "condition": [f"{s}/{d}" if conditions else d for _, s, d in plan]}
    return _publish_demos(store, base, frames, episodes, seed), noise2.reshape(-1)


def _publish_demos(store: Path, task: Task, frames: dict[str, list[Any]], ep: dict[str, list[Any]], seed: int) -> str:
    E, T = len(ep["length"]), ep["length"][0]
    stack = lambda k: np.stack(frames[k]).astype(np.float64)  # noqa: E731
    frame_index = np.tile(np.arange(T), E)
    data_frames = {
        "index": np.arange(E * T), "episode_index": np.repeat(np.arange(E), T), "frame_index": frame_index,
        "timestamp": frame_index * task.dt, "task_index": np.zeros(E * T, dtype=np.int64), "next.done": frame_index == T - 1,
        "observation.state": stack("x"), "observation.next_state": stack("x_next"), "observation.goal": stack("goal"),
        "action": stack("u_h"), "assist.action": stack("u_h"), "action.executed": stack("u_h"),
    }
    episodes = {
        "episode_index": list(range(E)), "tasks": [[task.name]] * E, "length": ep["length"], "data/chunk_index": [0] * E,
        "data/file_index": [0] * E, "dataset_from_index": [e * T for e in range(E)], "dataset_to_index": [(e + 1) * T for e in range(E)],
        "meta/episodes/chunk_index": [0] * E, "meta/episodes/file_index": [0] * E, "task": [task.name] * E, "learner": [""] * E,
        "participant": ep["participant"], "condition": ep["condition"], "seed": [-1] * E, "theta_star": [list(task.theta_star)] * E,
    }
    config = {"task": TaskRecord.of(task).settings()}
    names, midle = demos_io.feature_names(task), demos_io.midle_info(task, config, 0.5)
    data = demos_io.DemosData(data_frames, episodes, names, round(1.0 / task.dt, 9), midle)
    st = Store(store)
    aid = artifact_id("demos", "ingest", {"study": seed, "conditions": ep["condition"], "frames": float(data_frames["action"].sum())}, [], [])
    with st.writer("demos", aid) as folder:
        summary = demos_io.write(folder, data)
        st.publish(folder, kind="demos", id=aid, stage="ingest", config={"study": seed}, inputs=[], seed=seed, summary=summary)
    return aid
