"""`midle simulate`: demonstrations of simulated human learners under a randomised robot."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store, policy_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.demos import FLOAT32_MAX
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.task_record import TaskRecord, task_of
from midle_cli.config import SimulateConfig, resolve_stage
from midle_cli.corrections import demo_robot
from midle_cli.errors import InvalidInputError, UsageError
from midle_cli.learners import Learner
from midle_cli.physics import make_dynamics
from midle_cli.rollout import RandomCorrection, Robot, Trajectory, rollout
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.baseline_robots import baseline_robot
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs
from midle_cli.tasks import Task
from midle_cli.teaching.robots import PassiveRobot

STAGE = "simulate"
KIND = "demos"
MAX_FRAMES = 10_000_000
"""Most frames (episodes x steps) one run simulates: every episode is held in memory at once (~500 bytes a frame)."""


BUILTIN_POLICIES = ("passive-learn", "random")
"""--policy values that name an untrained baseline instead of a policy artifact: uR = uH, or white noise."""


def _identity(
    resolved: Resolved[SimulateConfig], store: Store | None, policy: str | None
) -> tuple[dict[str, Any], list[dict[str, str]], Artifact | None]:
    """The config recorded, the inputs and the policy artifact (None without one or for a built-in baseline)."""
    config = resolved.as_dict(STAGE)
    if policy is None:
        return config, [], None
    config[STAGE]["policy"] = policy if policy in BUILTIN_POLICIES else None
    if policy in BUILTIN_POLICIES or store is None:
        return config, [], None
    art = store.load("policy", policy)
    return config, [store.input_record("policy", art.id, "policy")], art


def policy_task(store: Store, policy: str | None) -> TaskRecord | None:
    """The task a policy artifact was trained on (None without one, or for a built-in baseline)."""
    if policy is None or policy in BUILTIN_POLICIES:
        return None
    return task_of("policy", store.load("policy", policy).path)


def resolve_settings(layers: Layers, store: Store | None = None, policy: str | None = None) -> Resolved[SimulateConfig]:
    """The stage's settings; with a policy artifact and no simulate.task, on the task the policy was trained on."""
    base = policy_task(store, policy) if store is not None and layers.flags.get("simulate.task") is None else None
    if base is not None:
        layers = layers._replace(flags={**layers.flags, "simulate.task": base.name})
    return resolve_stage(SimulateConfig, layers, uses_learner=True, task_base=base)


def demos_id(resolved: Resolved[SimulateConfig], store: Store | None = None, policy: str | None = None) -> str:
    """Id of the demos artifact these settings (and policy) make: a hash of the resolved settings, inputs and code version."""
    config, inputs, _ = _identity(resolved, store, policy)
    return artifact_id(KIND, STAGE, config, inputs=inputs, raw_inputs=[])


@holds_inputs
def run(
    resolved: Resolved[SimulateConfig], store: Store, *, policy: str | None = None, force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Simulate the configured learners and publish a demos artifact (or find it up to date).

    With ``policy`` (a policy artifact, or passive-learn / random) the robot's corrections come from
    that baseline and episodes start as in evaluation (the task's start and theta_0): the policy's own rollouts.
    """
    cfg, task, learner_cfg = resolved.stage, resolved.task, resolved.learner
    assert learner_cfg is not None
    check_size(cfg.episodes, task.steps)
    config, inputs, policy_art = _identity(resolved, store, policy)
    aid = artifact_id(KIND, STAGE, config, inputs=inputs, raw_inputs=[])
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    generator = torch.Generator().manual_seed(cfg.seed)
    learner = Learner(task, learner_cfg)
    state, theta0 = task.initial(cfg.episodes, generator, demo=policy is None)
    if policy is None:
        robot = demo_robot(cfg.robot, task, state, generator)
    else:
        robot = policy_robot(store, policy_art, policy, task, theta0, resolved, generator)
    report = (lambda t: progress(t, task.steps)) if progress else None
    dynamics = make_dynamics(task, cfg.physics, cfg.episodes)
    traj = rollout(task, learner, robot, state, theta0, task.steps, cfg.alpha, generator, report, dynamics=dynamics)
    check_finite(traj, task)
    data = to_demos(traj, task, seed=cfg.seed, learner=learner_cfg.name, config=config, alpha=cfg.alpha)
    if policy is not None:
        data.episodes["policy"] = [policy_art.id if policy_art else policy] * cfg.episodes
    with store.writer(KIND, aid) as folder:
        summary = demos_io.write(folder, data)
        summary.update(task=task.name, learner=learner_cfg.name)
        if policy is not None:
            summary.update(policy=policy_art.id if policy_art else policy)
        art, _ = store.publish(
            folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, seed=cfg.seed, summary=summary, force=force
        )
    return StageResult(art, False, summary)


def policy_robot(
    store: Store, art: Artifact | None, name: str, task: Task, theta0: torch.Tensor, resolved: Resolved[SimulateConfig],
    generator: torch.Generator,
) -> Robot:
    """The robot of a policy artifact (as evaluate runs it against the true learner) or of a built-in baseline."""
    cfg, learner_cfg = resolved.stage, resolved.learner
    assert learner_cfg is not None  # simulate always resolves a learner
    if art is None:
        return PassiveRobot() if name == "passive-learn" else RandomCorrection(task, task.assist_scale, generator)
    info = policy_io.read_info(art.path)
    if info["task"]["name"] != task.name:
        raise InvalidInputError(f"--policy {art.id} was trained for task {info['task']['name']}, not {task.name}; "
                                f"fix: give a policy of {task.name} or drop --task")
    model = store.load("model", info["model"]).path if info.get("mode") == "model" else None
    spec = {"baseline": info["baseline"], "episodes": cfg.episodes, "seeds": [cfg.seed], "seed": cfg.seed, "random_scale": None,
            "policy": str(art.path), "model": str(model) if model else None, "learner": learner_cfg.to_json(),
            "alpha": cfg.alpha}
    return baseline_robot(spec, task, theta0)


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
