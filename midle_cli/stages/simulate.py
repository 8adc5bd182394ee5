"""`midle simulate`: demonstrations of simulated human learners under a randomised robot."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store, policy_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.demos import FLOAT32_MAX
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.recorded_task import task_of
from midle_cli.artifacts.task_record import TaskRecord, check_same_task
from midle_cli.config import SimulateConfig, resolve_stage
from midle_cli.corrections import demo_robot
from midle_cli.errors import InvalidInputError, UsageError
from midle_cli.learners import Learner
from midle_cli.physics import make_dynamics
from midle_cli.rollout import Robot, Trajectory, rollout
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.baseline_robots import baseline_robot
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs, torch_threads
from midle_cli.tasks import Task
from midle_cli.tasks.linear import LinearTask
from midle_cli.teaching import study
from midle_cli.teaching.baselines import BASELINES, UNTRAINED_BASELINES

STAGE = "simulate"
KIND = "demos"
MAX_FRAMES = 10_000_000
"""Most frames (episodes x steps) one run simulates: every episode is held in memory at once (~500 bytes a frame)."""


BUILTIN_POLICIES = tuple(dict.fromkeys(b for names in UNTRAINED_BASELINES.values() for b in names))
"""--policy values that name an untrained baseline instead of a policy artifact: uR = uH, or white noise."""


def _identity(
    resolved: Resolved[SimulateConfig], store: Store | None, policies: list[str]
) -> tuple[dict[str, Any], list[dict[str, str]], list[Artifact | None]]:
    """The config recorded, the inputs and each policy's artifact (None for a built-in baseline, or without a store)."""
    config = resolved.identity(STAGE)  # a user study's settings are recorded only with its conditions, so demos keep their ids
    if not policies:
        return config, [], []
    named = [p for p in policies if p in BUILTIN_POLICIES]
    config[STAGE]["policy"] = (named[0] if len(policies) == 1 else named) if named else None
    arts = [None if p in BUILTIN_POLICIES or store is None else store.load("policy", p) for p in policies]
    found = [a for a in arts if a is not None]
    roles = ["policy"] if len(found) == 1 else [f"policy {i}" for i in range(len(found))]
    return config, [store.input_record("policy", a.id, role) for a, role in zip(found, roles)] if store else [], arts


def policy_task(store: Store, policies: list[str]) -> TaskRecord | None:
    """The task the first policy artifact was trained on (None without one, or for built-in baselines alone)."""
    trained = [p for p in policies if p not in BUILTIN_POLICIES]
    return task_of("policy", store.load("policy", trained[0]).path) if trained else None


def resolve_settings(layers: Layers, store: Store | None = None, policy: str | list[str] | None = None) -> Resolved[SimulateConfig]:
    """The stage's settings; with a policy artifact and no simulate.task, on the task the (first) policy was trained on."""
    policies = _policies(policy)
    base = policy_task(store, policies) if store is not None and layers.flags.get("simulate.task") is None \
        and layers.task_file is None else None
    if base is not None:
        layers = layers._replace(flags={**layers.flags, "simulate.task": base.name})
    return resolve_stage(SimulateConfig, layers, uses_learner=True, task_base=base)


def _policies(policy: str | list[str] | None) -> list[str]:
    return [] if policy is None else [policy] if isinstance(policy, str) else list(policy)


def demos_id(resolved: Resolved[SimulateConfig], store: Store | None = None, policy: str | list[str] | None = None) -> str:
    """Id of the demos artifact these settings (and policies) make: a hash of the resolved settings, inputs and code version."""
    config, inputs, _ = _identity(resolved, store, _policies(policy))
    return artifact_id(KIND, STAGE, config, inputs=inputs, raw_inputs=[])


@holds_inputs
def run(
    resolved: Resolved[SimulateConfig], store: Store, *, policy: str | list[str] | None = None, force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Simulate the configured learners and publish a demos artifact (or find it up to date).

    With ``policy`` (a policy artifact, or passive-learn / random) the robot's corrections come from
    that baseline and episodes start as in evaluation (the task's start and theta_0): the policy's own rollouts.
    With ``simulate.conditions`` it is a simulated user study (``midle_cli.teaching.study``): active-teaching
    conditions run the policy trained for their dynamics, no-teaching ones Passive Learn.
    """
    cfg, task, learner_cfg = resolved.stage, resolved.task, resolved.learner
    assert learner_cfg is not None
    policies = _policies(policy)
    check_size(cfg.participants * cfg.trials * len(cfg.conditions) if cfg.conditions else cfg.episodes, task.steps)
    config, inputs, arts = _identity(resolved, store, policies)
    aid = artifact_id(KIND, STAGE, config, inputs=inputs, raw_inputs=[])
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    with torch_threads(1):  # as on a Dask worker; a batched Cholesky of 50 3x3 matrices took 4.7 ms on 2 threads, 6.5 us on 1 (load 5)
        if cfg.conditions:
            data = _user_study(resolved, store, policies, arts, config, progress)
        else:
            data = _demos(resolved, store, policies[0] if policies else None, arts[0] if arts else None, config, progress)
    with store.writer(KIND, aid) as folder:
        summary = demos_io.write(folder, data)
        summary.update(task=task.name, learner=learner_cfg.name)
        if policies:
            ids = [a.id if a else p for p, a in zip(policies, arts)]
            summary.update(policy=ids[0] if len(ids) == 1 else ids)
        if cfg.conditions:
            summary.update(participants=cfg.participants, trials=cfg.trials, conditions=list(cfg.conditions))
        art, _ = store.publish(
            folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, seed=cfg.seed, summary=summary, force=force
        )
    return StageResult(art, False, summary)


def _demos(
    resolved: Resolved[SimulateConfig], store: Store, policy: str | None, policy_art: Artifact | None, config: dict[str, Any],
    progress: Progress | None,
) -> demos_io.DemosData:
    """Demos of cfg.episodes learners under the demo robot, or under one policy's robot."""
    cfg, task, learner_cfg = resolved.stage, resolved.task, resolved.learner
    assert learner_cfg is not None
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
    return data


def _user_study(
    resolved: Resolved[SimulateConfig], store: Store, policies: list[str], arts: list[Artifact | None], config: dict[str, Any],
    progress: Progress | None = None,
) -> demos_io.DemosData:
    """The simulated user study's demos: participants x conditions x trials episodes, ordered by participant."""
    cfg, task, learner_cfg = resolved.stage, resolved.task, resolved.learner
    assert learner_cfg is not None
    conditions = study.study_conditions(task, cfg.conditions)
    chosen = [_condition_policy(c, policies, arts) for c in conditions]

    def robot_for(cond: study.StudyCondition, theta0: torch.Tensor) -> Robot:
        name, art = chosen[conditions.index(cond)]
        generator = torch.Generator().manual_seed(cfg.seed)  # used by the random baseline alone
        return policy_robot(store, art, name, cond.task, theta0, resolved, generator, episodes=cfg.participants)

    runs = study.simulate_study(conditions, learner_cfg, cfg.participants, cfg.trials, cfg.alpha, cfg.seed, robot_for,
                                lambda t, episodes: make_dynamics(t, cfg.physics, episodes), progress)
    traj, keys = study.stack(runs)
    check_finite(traj, task)
    data = to_demos(traj, task, seed=cfg.seed, learner=learner_cfg.name, config=config, alpha=cfg.alpha)
    seeds = study.participant_seeds(cfg.seed, cfg.participants)
    e = data.episodes
    e["participant"] = [f"p{p + 1:02d}" for p, _, _ in keys]
    e["condition"] = [conditions[c].label for _, c, _ in keys]
    e["trial"] = [trial + 1 for _, _, trial in keys]
    e["seed"] = [seeds[p] for p, _, _ in keys]
    e["theta_star"] = [list(conditions[c].task.theta_star) for _, c, _ in keys]
    e["policy"] = [picked.id if (picked := chosen[c][1]) else chosen[c][0] for _, c, _ in keys]
    return data


def _condition_policy(cond: study.StudyCondition, policies: list[str], arts: list[Artifact | None]) -> tuple[str, Artifact | None]:
    """(name, artifact) of the robot a condition runs: Passive Learn without teaching, else the policy trained for its dynamics."""
    if cond.strategy == study.NO:
        return "passive-learn", None
    trained = [(p, a) for p, a in zip(policies, arts) if a is not None]
    dynamics = {a.id: str(task_of("policy", a.path).constants.get("condition", "")) for _, a in trained}
    fits = [(p, a) for p, a in trained if not cond.dynamics or dynamics[a.id] == cond.dynamics]
    if len(fits) != 1:
        listed = ", ".join(f"{a.id} ({dynamics[a.id] or 'no condition'})" for _, a in trained) or "none"
        raise UsageError(f"--condition '{cond.label}' needs exactly one --policy trained for dynamics "
                         f"'{cond.dynamics or cond.task.condition}', found {len(fits)} among the policies given: {listed}; "
                         f"fix: --policy a policy of `midle teach` on task.condition={cond.dynamics or cond.task.condition}")
    return fits[0]


def policy_robot(
    store: Store, art: Artifact | None, name: str, task: Task, theta0: torch.Tensor, resolved: Resolved[SimulateConfig],
    generator: torch.Generator, episodes: int | None = None,
) -> Robot:
    """The robot of a policy artifact (as evaluate runs it against the true learner) or of a built-in baseline.

    ``episodes`` is the batch it acts on (default simulate.episodes).
    """
    cfg, learner_cfg = resolved.stage, resolved.learner
    episodes = cfg.episodes if episodes is None else episodes
    assert learner_cfg is not None  # simulate always resolves a learner
    if art is None:
        return BASELINES[name].robot(task, None, generator)  # an untrained baseline, its perturbations drawn from the episodes' stream
    info = policy_io.read_info(art.path)
    if info["task"]["name"] != task.name:
        trained = info["task"]["name"]
        own = "--task-file with the task file it was trained on" if trained == LinearTask.name else f"--task {trained}"
        raise InvalidInputError(f"--policy {art.id} was trained for task {info['task']['name']}, not {task.name}; "
                                f"fix: give a policy of {task.name}, or run it on its own task ({own})")
    check_same_task(task, task_of("policy", art.path), f"policy {art.id}")
    model = store.load("model", info["model"]).path if BASELINES[info["baseline"]].reads_f_phi else None
    spec = {"baseline": info["baseline"], "episodes": episodes, "seeds": [cfg.seed], "seed": cfg.seed, "random_scale": None,
            "policy": str(art.path), "info": info, "model": str(model) if model else None, "learner": learner_cfg.to_json(),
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
