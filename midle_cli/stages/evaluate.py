"""`midle evaluate`: every baseline against the true simulated learner, over many seeds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store, evaluation_io, policy_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.recorded_task import task_of
from midle_cli.artifacts.task_record import TaskRecord, check_same_task
from midle_cli.config import EvaluateConfig, resolve_stage
from midle_cli.errors import ArtifactError, InvalidInputError, UsageError
from midle_cli.executors import run_jobs
from midle_cli.identity import counted
from midle_cli.learners import Learner, LearnerConfig, learner_config
from midle_cli.physics import check_physics, make_dynamics
from midle_cli.planning import PlanningRobot
from midle_cli.rollout import rollout
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.baseline_robots import baseline_robot, robot_kind
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs, loaded
from midle_cli.tasks import Task
from midle_cli.teaching.baselines import BASELINES, ORDER, UNTRAINED_BASELINES, task_family
from midle_cli.teaching.metrics import episode_summary, step_metrics
from midle_cli.teaching.people import evaluation_draws, people_theta0

STAGE = "evaluate"
KIND = "evaluation"
MAX_ROWS = 2_000_000
"""Most step rows (baselines x seeds x episodes x steps) one evaluation gathers: all are held in memory, about 2.5 KB each
(a lander evaluation of 300,000 rows peaked at 1.16 GB), so the limit is about the 5 GB of simulate's 10M frames."""


class Policy(NamedTuple):
    """A policy to evaluate: its artifact and its policy.json, read once."""

    artifact: Artifact
    info: dict[str, Any]


def find_policies(store: Store, refs: Sequence[str | Artifact] | None, task_name: str | None) -> list[Artifact]:
    """The given policies, or the newest policy of each trained baseline (for --task or the newest task)."""
    if refs:
        return [loaded(store, "policy", ref) for ref in refs]
    arts = store.artifacts("policy")
    if task_name is None and arts:
        task_name = arts[-1].record.summary["task"]
    newest: dict[str, Artifact] = {}
    for art in arts:  # oldest first, so the newest of each baseline stays
        if art.record.summary["task"] == task_name:
            newest[art.record.summary["baseline"]] = art
    if not newest:
        raise ArtifactError(f"no policy artifact{' for ' + task_name if task_name else ''} in store {store.root}; fix: run `midle teach` first")
    return [store.load("policy", a.id) for a in newest.values()]


def read_policies(store: Store, refs: Sequence[str | Artifact | Policy] | None, task_name: str | None) -> list[Policy]:
    """The policies ``find_policies`` names, each policy.json read once (policies given as ``Policy`` are kept as they are)."""
    given = [r for r in refs or [] if isinstance(r, Policy)]
    rest = [r for r in refs or [] if not isinstance(r, Policy)]
    found = find_policies(store, rest, task_name) if rest or not given else []
    return given + [Policy(a, policy_io.read_info(a.path)) for a in found]


def resolve_settings(store: Store, layers: Layers, policies: list[str] | None, task: str | None) -> tuple[Resolved[EvaluateConfig], list[Policy]]:
    """The stage's settings on the task of the (first) policy, and the policies (found, loaded, verified and read here, once)."""
    read = read_policies(store, policies, task)
    recorded = TaskRecord.from_json(read[0].info.get("task") or {}, f"policy {read[0].artifact.id}")
    return resolve_stage(EvaluateConfig, layers, task_base=recorded), read


def _jobs(cfg: EvaluateConfig, task: Task, learner: LearnerConfig, policies: dict[str, Policy], models: dict[str, Path]) -> list[dict[str, Any]]:
    family = task_family(task.name)
    baselines = [b for b in ORDER if b in policies or b in UNTRAINED_BASELINES[family]]
    record = TaskRecord.of(task).to_json()
    seeds = [cfg.seed + s for s in range(cfg.seeds)]
    batched = {b for b in baselines if b in policies and robot_kind(policies[b].info, str(policies[b].artifact.path)).batches_seeds}
    groups = [(b, seeds) if b in batched else (b, [s]) for b in baselines for s in (seeds[:1] if b in batched else seeds)]
    return [
        {"baseline": b, "seed": group[0], "seeds": group, "episodes": cfg.episodes, "task": record,
         "learner": learner.to_json(), "alpha": cfg.alpha, "physics": cfg.physics, "random_scale": cfg.random_scale,
         "policy": str(policies[b].artifact.path) if b in policies else None, "info": policies[b].info if b in policies else None,
         "model": str(models[b]) if b in models else None, "people": cfg.people, "streams": cfg.streams}
        for b, group in groups
    ]


def run_job(spec: dict[str, Any]) -> dict[str, np.ndarray]:
    """One baseline, its seeds (one, or every seed for a planner), all their episodes: per-step columns (seeds * E * T rows).

    Seed s's episodes draw from a shared stream of their own (teaching/people.py: ``spec["streams"]`` says which) as they
    would alone, so grouping seeds changes no number; ``spec["people"]`` says where each person's theta_0 comes from.
    """
    torch.set_num_threads(1)
    task = TaskRecord.from_json(spec["task"], f"job {spec['baseline']} seed {spec['seed']}").build()
    seeds = spec["seeds"]
    draws = evaluation_draws(seeds, spec["streams"])
    E = spec["episodes"] * len(seeds)
    state, theta0 = task.initial(E, draws, demo=False)
    theta0 = people_theta0(task, theta0, seeds, spec["people"])
    robot = baseline_robot(spec, task, theta0)
    learner = Learner(task, LearnerConfig.from_json(spec["learner"]))
    dynamics = make_dynamics(task, spec["physics"], E)
    traj = rollout(task, learner, robot, state, theta0, task.steps, spec["alpha"], draws, dynamics=dynamics)
    m = step_metrics(task, traj)
    T = task.steps
    rows = {name: getattr(m, name).reshape(-1).numpy() for name in m._fields}
    for name, value in (("theta", traj.theta), ("theta_hat", traj.theta_hat), ("x", traj.x), ("goal", traj.goal), ("u_h", traj.u_h), ("u", traj.u)):
        rows[name] = value.reshape(E * T, -1).numpy()
    seed_of, episode_of = np.asarray(seeds)[np.arange(E) // spec["episodes"]], np.arange(E) % spec["episodes"]
    rows["seed"], rows["episode"], rows["t"] = np.repeat(seed_of, T), np.repeat(episode_of, T), np.tile(np.arange(T), E)
    rows["episode:seed"], rows["episode:episode"] = seed_of, episode_of
    if isinstance(robot, PlanningRobot):  # measured, so kept out of the reproduced tables (the manifest's `measured`)
        rows["measured:plan_ms"] = np.asarray(robot.plan_seconds) * 1000.0 / E
    summary = episode_summary(m)
    for name in summary._fields:
        rows[f"episode:{name}"] = getattr(summary, name).numpy()
    return rows


def evaluation_inputs(store: Store, policies: dict[str, str]) -> list[dict[str, str]]:
    """The input records of an evaluation: one policy id (and digest) per baseline, in baseline order."""
    return [store.input_record("policy", id, b) for b, id in sorted(policies.items())]


def evaluation_id(resolved: Resolved[EvaluateConfig], store: Store, policies: dict[str, str]) -> str:
    """Id of the evaluation of ``{baseline: policy id}`` under these settings (how jobs run does not count)."""
    return artifact_id(KIND, STAGE, resolved.identity(STAGE), evaluation_inputs(store, policies), [])


@holds_inputs
def run(
    resolved: Resolved[EvaluateConfig], store: Store, *, policies: Sequence[str | Artifact | Policy] | None = None, force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Evaluate every baseline and publish an evaluation artifact (or find it up to date)."""
    cfg, task = resolved.stage, resolved.task
    check_physics(task.name, cfg.physics)  # here, not in a job: a wrong physics fails before any worker starts
    by_baseline, models, learner = _check_policies(store, read_policies(store, policies, cfg.task), task, cfg)
    check_size(cfg, task, [b for b in ORDER if b in by_baseline or b in UNTRAINED_BASELINES[task_family(task.name)]])
    config = resolved.as_dict(STAGE)
    policy_ids = {b: p.artifact.id for b, p in by_baseline.items()}
    inputs = evaluation_inputs(store, policy_ids)
    aid = evaluation_id(resolved, store, policy_ids)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    jobs = _jobs(cfg, task, learner, by_baseline, models)
    done = (lambda n: progress(n, len(jobs))) if progress else None
    results = run_jobs(run_job, jobs, backend=cfg.backend, workers=cfg.workers, scheduler=cfg.scheduler, on_done=done,
                       connect_timeout=cfg.connect_timeout)
    steps, episodes, measured = _tables(jobs, results)
    info: dict[str, Any] = {"task": TaskRecord.of(task).to_json(), "learner": learner.to_json(),
            "physics": cfg.physics, "steps": task.steps, "theta_names": list(task.layout.names),
            "baselines": sorted({j["baseline"] for j in jobs}, key=ORDER.index), "policies": policy_ids}
    info.update({k: getattr(cfg, k) for k in ("people", "streams") if counted(cfg, k)})  # absent: as before the settings
    summary = _summary(task, info["baselines"], episodes, cfg)
    with store.writer(KIND, aid) as folder:
        evaluation_io.write(folder, steps, episodes, info)
        art, _ = store.publish(folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, seed=cfg.seed, summary=summary,
                               measured=measured, force=force)
    return StageResult(art, False, summary)


def check_size(cfg: EvaluateConfig, task: Task, baselines: list[str]) -> None:
    """A UsageError when the evaluation's step rows (baselines x seeds x episodes x steps) are more than MAX_ROWS."""
    rows = len(baselines) * cfg.seeds * cfg.episodes * task.steps
    if rows > MAX_ROWS:
        raise UsageError(
            f"evaluate: {len(baselines)} baselines x {cfg.seeds} seeds x {cfg.episodes} episodes x {task.steps} steps = {rows} step rows "
            f"is more than the {MAX_ROWS} one evaluation holds in memory (about {MAX_ROWS * 2500 // 10**9} GB); fix: fewer --seeds "
            "or --episodes, or several evaluations with different --seed values"
        )


def _check_policies(
    store: Store, policies: list[Policy], task: Task, cfg: EvaluateConfig
) -> tuple[dict[str, Policy], dict[str, Path], LearnerConfig]:
    by_baseline: dict[str, Policy] = {}
    models: dict[str, Path] = {}
    learners = []
    for art, info in policies:
        if info["task"]["name"] != task.name:
            raise InvalidInputError(f"policy {art.id} was trained for task {info['task']['name']}, the evaluation is {task.name}; "
                                    "fix: give policies of one task")
        check_same_task(task, task_of("policy", art.path), f"policy {art.id}")
        if info["baseline"] in by_baseline:
            raise UsageError(f"two policies for baseline {info['baseline']} ({by_baseline[info['baseline']].artifact.id}, {art.id}); give one")
        robot_kind(info, str(art.path / policy_io.INFO))  # an unknown policy type fails here, before any job starts
        by_baseline[info["baseline"]] = Policy(art, info)
        if BASELINES[info["baseline"]].reads_f_phi:
            models[info["baseline"]] = store.load("model", info["model"]).path
        if info["learner"]:
            learners.append(info["learner"])
    if cfg.learner is not None:
        learner = learner_config(task, cfg.learner)
    elif learners:
        learner = LearnerConfig.from_json(learners[0])
    else:
        raise InvalidInputError("the policies' models were fitted to real data, so there is no true learner; fix: give --learner")
    learner.validate(task)
    return by_baseline, models, learner


def _tables(jobs: list[dict[str, Any]], results: list[dict[str, np.ndarray]]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None]:
    """(step columns, episode columns, the measured wall times: {"plan_ms": {baseline: ms per episode at each t}} or None)."""
    steps: dict[str, list[Any]] = {}
    episodes: dict[str, list[Any]] = {}
    plan_ms: dict[str, list[float]] = {}
    for job, rows in zip(jobs, results):
        n, e = len(rows["t"]), len(rows["episode:theta_error_auc"])
        steps.setdefault("baseline", []).extend([job["baseline"]] * n)
        for key, array in rows.items():
            if key == "measured:plan_ms":
                plan_ms[job["baseline"]] = [round(float(v), 6) for v in array]
            elif key.startswith("episode:"):
                name = key.split(":", 1)[1]
                episodes.setdefault("return" if name == "ret" else name, []).extend(array.tolist())
            else:
                steps.setdefault(key, []).extend(array.tolist())
        episodes.setdefault("baseline", []).extend([job["baseline"]] * e)
    return steps, episodes, ({"plan_ms": plan_ms} if plan_ms else None)


def _summary(task: Task, baselines: list[str], episodes: dict[str, Any], cfg: EvaluateConfig) -> dict[str, Any]:
    out: dict[str, Any] = {"task": task.name, "seeds": cfg.seeds, "episodes": cfg.episodes, "physics": cfg.physics}
    names = np.asarray(episodes["baseline"])
    for b in baselines:
        sel = names == b
        out[b] = {k: round(float(np.mean(np.asarray(episodes[k])[sel])), 6)
                  for k in ("theta_error_auc", "effort_first_quarter", "effort_last_quarter", "task_cost_total")}
    return out
