"""Live sessions become data: a server run's session logs published as one demos artifact (LeRobot v3).

Each session is an episode: its participant and condition, the policy, the session id and how it
ended. Each step whose next state is known is a frame: x_t, x_{t+1}, the goal, uH_t, uR_t, the
executed u_t, and what the robot did (its belief theta^_t and, where it keeps one, its std, the
server's compute time, whether the watchdog or a pause zeroed the correction, when the step
arrived). A simulated participant's true theta_t, where every frame has one, is ``learner.theta``.
The artifact holds the logs themselves too (``raw/sessions/``); its id is a hash of them, so
publishing a run twice finds it up to date, and ``recover`` publishes the runs a killed server
left.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from midle_cli.artifacts import Store, session_log
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id, sha256_file
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import InvalidInputError
from midle_cli.stages.common import StageResult, existing
from midle_cli.tasks import Task

STAGE = "serve"
KIND = "demos"
RAW = "raw/sessions"
VECTORS = {"x": "observation.state", "x_next": "observation.next_state", "goal": "observation.goal", "u_h": "action",
           "u_r": "assist.action", "u": "action.executed", "theta_hat": "assist.theta_hat", "theta_std": "assist.theta_std",
           "theta": "learner.theta"}
"""Step record fields and the demos columns they are stored in; the last three only where every frame has them."""
SCALARS = {"compute_ms": "assist.compute_ms", "watchdog": "assist.watchdog", "paused": "assist.paused", "arrival_s": "assist.arrival_s"}


def session_frames(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The complete frames of one session's records: each step with the next step's x (or the end's) as x_next."""
    steps = [r for r in records if r["e"] == "step"]
    end = next((r for r in records if r["e"] == "end"), None)
    nexts = [s["x"] for s in steps[1:]] + [end.get("x") if end else None]
    return [{**s, "x_next": x_next} for s, x_next in zip(steps, nexts) if x_next is not None]


def _episode(hello: dict[str, Any], end: dict[str, Any] | None, frames: list[dict[str, Any]], task: Task) -> dict[str, Any]:
    truth = all(f.get("theta") is not None for f in frames)
    return {"task": task.name, "learner": hello.get("learner") or "", "participant": hello["participant"],
            "condition": hello.get("condition", ""), "seed": -1 if hello.get("seed") is None else int(hello["seed"]),
            "theta_star": list(task.theta_star), "theta_0": list(frames[0]["theta"]) if truth else None,
            "policy": hello["policy"], "session": hello["session"], "outcome": end["outcome"] if end else "interrupted",
            "started": hello.get("started", "")}


def to_demos(sessions: list[session_log.SessionRecords], task: Task, config: dict[str, Any], alpha: float) -> demos_io.DemosData:
    """The demos of a run's sessions: one episode per session with at least one complete frame, in the order they began."""
    episodes: list[dict[str, Any]] = []
    frames: list[dict[str, Any]] = []
    lengths: list[int] = []
    for s in sessions:
        found = session_frames(s.records)
        if found:
            end = next((r for r in s.records if r["e"] == "end"), None)
            episodes.append(_episode(s.records[0], end, found, task))
            frames += found
            lengths.append(len(found))
    E, N = len(lengths), len(frames)
    frame_index = np.concatenate([np.arange(k) for k in lengths])
    columns: dict[str, np.ndarray] = {
        "index": np.arange(N), "episode_index": np.repeat(np.arange(E), lengths), "frame_index": frame_index,
        "timestamp": frame_index * task.dt, "task_index": np.zeros(N, dtype=np.int64),
        "next.done": np.concatenate([np.arange(k) == k - 1 for k in lengths]),
    }
    for field, column in VECTORS.items():
        if all(f.get(field) is not None for f in frames):
            columns[column] = np.asarray([f[field] for f in frames], dtype=np.float64)
    for field, column in SCALARS.items():
        columns[column] = np.asarray([f[field] for f in frames], dtype=bool if column.endswith(("watchdog", "paused")) else np.float64)
    table: dict[str, list[Any]] = {
        "episode_index": list(range(E)), "tasks": [[task.name]] * E, "length": lengths,
        "data/chunk_index": [0] * E, "data/file_index": [0] * E,
        "dataset_from_index": [int(v) for v in np.cumsum([0, *lengths[:-1]])], "dataset_to_index": [int(v) for v in np.cumsum(lengths)],
        "meta/episodes/chunk_index": [0] * E, "meta/episodes/file_index": [0] * E,
    }
    for key in episodes[0] if episodes else ():
        if key != "theta_0" or all(e[key] is not None for e in episodes):
            table[key] = [e[key] for e in episodes]
    names = {**demos_io.feature_names(task), "assist.theta_hat": list(task.layout.names), "assist.theta_std": list(task.layout.names)}
    return demos_io.DemosData(columns, table, names, round(1.0 / task.dt, 9), demos_io.midle_info(task, config, alpha))


def publish_run(store: Store, run: Path) -> StageResult | None:
    """Publish a run's sessions as one demos artifact (or find it up to date); None when no session has a complete frame."""
    sessions = [s for s in (session_log.read_session(p) for p in session_log.session_logs(run)) if s.records]
    if not any(session_frames(s.records) for s in sessions):
        session_log.mark_published(run, "")  # nothing to publish: recovery does not look at it again
        return None
    hello = sessions[0].records[0]
    policies = sorted({s.records[0]["policy"] for s in sessions})
    if len(policies) != 1 or any(s.records[0]["task"] != hello["task"] for s in sessions):
        raise InvalidInputError(f"{run}: its sessions ran {len(policies)} policies or differing tasks; one run serves one policy; "
                                "fix: move the logs of other runs out of this folder")
    task = TaskRecord.from_json(hello["task"], f"session log {sessions[0].path}").build()
    config = {STAGE: {"policy": policies[0], "alpha": hello["alpha"]}, "task": TaskRecord.of(task).settings()}
    raw_inputs = [{"path": str(s.path.resolve()), "sha256": sha256_file(s.path), "size": s.path.stat().st_size} for s in sessions]
    inputs = [store.input_record("policy", policies[0], "policy")] if store.find("policy", policies[0]) else []
    aid = artifact_id(KIND, STAGE, config, inputs=inputs, raw_inputs=raw_inputs)
    found = existing(store, KIND, aid, force=False)
    if found is None:
        data = to_demos(sessions, task, config, float(hello["alpha"]))
        with store.writer(KIND, aid) as folder:
            summary = demos_io.write(folder, data, source=f"live sessions of {run.name}")
            (folder / RAW).mkdir(parents=True)
            for s in sessions:
                shutil.copyfile(s.path, folder / RAW / s.path.name)
            summary.update(task=task.name, policy=policies[0], sessions=len(sessions), run=run.name,
                           torn_lines=sum(s.torn for s in sessions))
            art, _ = store.publish(folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, raw_inputs=raw_inputs,
                                   seed=None, summary=summary)
        found = StageResult(art, False, summary)
    session_log.mark_published(run, found.artifact.id)
    return found


def recover(store: Store) -> list[StageResult]:
    """Publish every run whose server is gone without publishing it (killed), oldest first."""
    found = (publish_run(store, run) for run in session_log.ended_runs(store.root))
    return [r for r in found if r is not None]
