"""`midle simulate`: demonstrations of simulated human learners under a randomised robot."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.demos import FLOAT32_MAX
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.config import SimulateConfig, resolve_stage
from midle_cli.corrections import demo_robot
from midle_cli.errors import InvalidInputError, UsageError
from midle_cli.learners import Learner
from midle_cli.physics import make_dynamics
from midle_cli.rollout import Trajectory, rollout
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs
from midle_cli.tasks import Task

STAGE = "simulate"
KIND = "demos"
MAX_FRAMES = 10_000_000
"""Most frames (episodes x steps) one run simulates: every episode is held in memory at once (~500 bytes a frame)."""


def resolve_settings(layers: Layers) -> Resolved[SimulateConfig]:
    """The stage's settings from these layers (simulate reads no artifact)."""
    return resolve_stage(SimulateConfig, layers, uses_learner=True)


def demos_id(resolved: Resolved[SimulateConfig]) -> str:
    """Id of the demos artifact these settings make (a hash of the resolved settings and the code version)."""
    return artifact_id(KIND, STAGE, resolved.as_dict(STAGE), inputs=[], raw_inputs=[])


@holds_inputs
def run(resolved: Resolved[SimulateConfig], store: Store, *, force: bool = False, progress: Progress | None = None) -> StageResult:
    """Simulate the configured learners and publish a demos artifact (or find it up to date)."""
    cfg, task, learner_cfg = resolved.stage, resolved.task, resolved.learner
    assert learner_cfg is not None
    check_size(cfg.episodes, task.steps)
    config = resolved.as_dict(STAGE)
    aid = demos_id(resolved)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    generator = torch.Generator().manual_seed(cfg.seed)
    learner = Learner(task, learner_cfg)
    state, theta0 = task.initial(cfg.episodes, generator, demo=True)
    robot = demo_robot(cfg.robot, task, state, generator)
    report = (lambda t: progress(t, task.steps)) if progress else None
    dynamics = make_dynamics(task, cfg.physics, cfg.episodes)
    traj = rollout(task, learner, robot, state, theta0, task.steps, cfg.alpha, generator, report, dynamics=dynamics)
    check_finite(traj, task)
    data = to_demos(traj, task, seed=cfg.seed, learner=learner_cfg.name, config=config, alpha=cfg.alpha)
    with store.writer(KIND, aid) as folder:
        summary = demos_io.write(folder, data)
        summary.update(task=task.name, learner=learner_cfg.name)
        art, _ = store.publish(
            folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=[], seed=cfg.seed, summary=summary, force=force
        )
    return StageResult(art, False, summary)


def check_size(episodes: int, steps: int) -> None:
    """Raise a UsageError when episodes x steps frames are more than one run can hold in memory (MAX_FRAMES)."""
    if episodes * steps > MAX_FRAMES:
        raise UsageError(
            f"simulate.episodes x task.steps = {episodes} x {steps} frames is more than the {MAX_FRAMES} one run holds "
            f"in memory (about {MAX_FRAMES * 500 // 10**9} GB); fix: fewer --episodes or --steps, or several runs with "
            "different --seed values"
        )


COLUMNS = {"x": "observation.state", "x_next": "observation.next_state", "goal": "observation.goal", "u_h": "action",
           "u_r": "assist.action", "u": "action.executed", "theta": "learner.theta"}
"""Trajectory fields and the demos columns they are stored in (as float32)."""


def check_finite(traj: Trajectory, task: Task) -> None:
    """Raise an InvalidInputError naming the first column, episode and step where the episodes left the float32 range."""
    for field, column in COLUMNS.items():
        values: torch.Tensor = getattr(traj, field)
        bad = ~(values.abs() <= FLOAT32_MAX).reshape(*values.shape[:2], -1).all(-1)  # (E, T); NaN counts as bad
        if bad.any():
            episode, step = (int(i) for i in bad.nonzero()[0])
            found = values[episode, step].flatten().tolist()
            raise InvalidInputError(
                f"simulate: {task.name} diverged: {column} is {found} in episode {episode} at step {step} (expected finite "
                f"values within the float32 range the demos store); the task's or learner's constants make the closed loop "
                f"unstable; fix: move the --set task.* / learner.* values back toward `midle config show --task {task.name}`"
            )


def to_demos(traj: Trajectory, task: Task, *, seed: int, learner: str, config: dict[str, Any], alpha: float) -> demos_io.DemosData:
    """Flatten a batch of (E, T) trajectories into the demos columns, episode-major."""
    E, T = traj.x.shape[:2]

    def flat(v: torch.Tensor) -> np.ndarray:
        return v.reshape(E * T, *v.shape[2:]).numpy()

    frame_index = np.tile(np.arange(T), E)
    frames = {
        "index": np.arange(E * T), "episode_index": np.repeat(np.arange(E), T), "frame_index": frame_index,
        "timestamp": frame_index * task.dt, "task_index": np.zeros(E * T, dtype=np.int64),
        "next.done": frame_index == T - 1,
        **{column: flat(getattr(traj, field)) for field, column in COLUMNS.items()},
    }
    episodes: dict[str, list[Any]] = {
        "episode_index": list(range(E)), "tasks": [[task.name]] * E, "length": [T] * E,
        "data/chunk_index": [0] * E, "data/file_index": [0] * E,
        "dataset_from_index": [e * T for e in range(E)], "dataset_to_index": [(e + 1) * T for e in range(E)],
        "meta/episodes/chunk_index": [0] * E, "meta/episodes/file_index": [0] * E,
        "task": [task.name] * E, "learner": [learner] * E,
        "participant": [f"sim-{seed}-{e}" for e in range(E)], "condition": [task.condition] * E,
        "seed": [seed] * E, "theta_star": [list(task.theta_star)] * E,
        "theta_0": traj.theta[:, 0].tolist(),
    }
    return demos_io.DemosData(frames, episodes, demos_io.feature_names(task), round(1.0 / task.dt, 9), demos_io.midle_info(task, config, alpha))
