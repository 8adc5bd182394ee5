"""`midle teach`: train a PPO robot policy that plans with the human's learning dynamics, or record a planner's settings."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store, model_io, policy_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.policy_curve import write_curve
from midle_cli.artifacts.recorded_task import task_of
from midle_cli.artifacts.task_record import TaskRecord, check_same_task
from midle_cli.config import TeachConfig, resolve_stage
from midle_cli.draws import Draws
from midle_cli.errors import InvalidInputError, UsageError
from midle_cli.identity import counted, recorded
from midle_cli.learners import Learner, LearnerConfig
from midle_cli.model import FPhi
from midle_cli.planning import Planner, PlannerSettings, PlanningRobot
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs, loaded, torch_threads
from midle_cli.tasks import Task
from midle_cli.teaching.baselines import BASELINES, TRAINED_BASELINES, Baseline, task_family
from midle_cli.teaching.human import HumanModel, human_model
from midle_cli.teaching.mdp import TeachingMDP
from midle_cli.teaching.oracle_choice import ORACLE_SEED_STRIDE, Candidate, choose
from midle_cli.teaching.robot_kinds import planner_kind
from midle_cli.teaching.robots import PolicyRobot, deterministic

if TYPE_CHECKING:
    from stable_baselines3 import PPO

STAGE = "teach"
KIND = "policy"
WARM_START_STREAM_OFFSET = 2_000_029  # the warm start's planner episodes: streams apart from PPO's environments (seed + i)


def resolve_settings(store: Store, layers: Layers, model: str | None) -> tuple[Resolved[TeachConfig], Artifact]:
    """The stage's settings on the task the model records, and the model (loaded and verified here, once)."""
    art = store.load("model", model)
    return resolve_stage(TeachConfig, layers, task_base=task_of("model", art.path)), art


def true_learner(store: Store, model_art: Artifact) -> LearnerConfig | None:
    """The learner of the demos the model was fitted to (None for ingested real data)."""
    demos_ids = model_art.record.input_ids(kind="demos")
    if not demos_ids or store.find("demos", demos_ids[0]) is None:
        return None
    block = demos_io.read_info(store.kind_dir("demos") / demos_ids[0])["midle"].get("learner")
    return LearnerConfig.from_json(block) if block else None


def check_baseline(baseline: str, task: Task) -> None:
    """A usage error when the baseline belongs to the other task family."""
    valid = TRAINED_BASELINES[task_family(task.name)]
    if baseline not in valid:
        raise UsageError(f"baseline {baseline} does not apply to task {task.name}; trained baselines: {', '.join(valid)}")


def _progress_callback(progress: Progress, total: int, per_update: int) -> Any:
    """An SB3 callback that moves the bar every step and reports each PPO update with the mean return of its recent episodes."""
    from stable_baselines3.common.callbacks import BaseCallback  # SB3 loads only when a policy is trained

    class _ProgressCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.updates = -(-total // per_update)  # PPO collects whole rollouts: ceil(total / steps per rollout)

        def _on_training_start(self) -> None:
            progress(0, total)

        def _on_step(self) -> bool:
            progress(min(self.num_timesteps, total), total)
            return True

        def _on_rollout_end(self) -> None:
            returns = [info["r"] for info in self.model.ep_info_buffer or []]
            mean = f"mean return {np.mean(returns):.4g}" if returns else "no episode finished yet"
            update = self.num_timesteps // per_update
            progress(min(self.num_timesteps, total), total, f"update {update}/{self.updates} {mean}")

    return _ProgressCallback()


def _curve_callback(steps: int) -> Any:
    """An SB3 callback that keeps, per PPO update, the mean episode return of its rollout and the return's effort part."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _CurveCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rows: dict[str, list[Any]] = {"update": [], "timesteps": [], "return_mean": [], "return_effort": [], "return_rest": []}
            self._reward, self._effort, self._count = 0.0, 0.0, 0

        def _on_step(self) -> bool:
            self._reward += float(np.sum(self.locals["rewards"]))
            self._effort += sum(info.get("effort", 0.0) for info in self.locals["infos"])
            self._count += len(self.locals["infos"])
            return True

        def _on_rollout_end(self) -> None:
            # every episode has the task's length, so an episode's mean return is steps x the mean step reward
            ret, effort = steps * self._reward / self._count, -steps * self._effort / self._count
            for key, value in zip(self.rows, (len(self.rows["update"]) + 1, self.num_timesteps, ret, effort, ret - effort)):
                self.rows[key].append(value)
            self._reward, self._effort, self._count = 0.0, 0.0, 0

    return _CurveCallback()


def policy_inputs(store: Store, model_id: str) -> list[dict[str, str]]:
    """The input record of a policy: the model it plans with (with its digest)."""
    return [store.input_record("model", model_id, "model")]


def policy_id(resolved: Resolved[TeachConfig], store: Store, model_id: str) -> str:
    """Id of the policy these settings train with model ``model_id``; settings the chosen planner ignores do not count."""
    return artifact_id(KIND, STAGE, resolved.identity(STAGE), policy_inputs(store, model_id), [])


@holds_inputs
def run(
    resolved: Resolved[TeachConfig], store: Store, *, model: str | Artifact | None = None, force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Train the configured baseline's policy with PPO (or record the planner's settings) and publish a policy artifact."""
    cfg, task = resolved.stage, resolved.task
    if cfg.task is not None and cfg.task != task.name:
        raise InvalidInputError(f"model was fitted to task {task.name}, not {cfg.task}; fix: drop --task or give a {cfg.task} model")
    check_baseline(cfg.baseline, task)
    baseline, kind = BASELINES[cfg.baseline], planner_kind(cfg.planner)
    model_art = loaded(store, "model", model)
    check_same_task(task, task_of("model", model_art.path), f"model {model_art.id}")
    learner = true_learner(store, model_art)
    if baseline.reads_truth and learner is None:
        raise InvalidInputError(f"oracle needs the true learner, but model {model_art.id} was fitted to demos without one (real data)")
    config = resolved.as_dict(STAGE)
    inputs = policy_inputs(store, model_art.id)
    aid = policy_id(resolved, store, model_art.id)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    info: dict[str, Any] = {"baseline": cfg.baseline, "task": TaskRecord.of(task).to_json(),
                            "learner": learner.to_json() if learner else None, "model": model_art.id, "alpha": cfg.alpha}
    if counted(cfg, "belief"):
        info["belief"] = cfg.belief  # absent: filter, so a default policy keeps the policy.json of before the setting
    f_phi = model_io.read(model_art.path)[0] if baseline.reads_f_phi else None
    human = _human(baseline, task, f_phi, learner)
    if not kind.network or cfg.warm_start == "mpc":
        Planner(task, human, cfg.mpc, cfg.alpha)  # a usage error now, not at evaluation, where it cannot plan through this model
    ppo, curve, mpc = None, None, cfg.mpc
    if kind.network:
        with torch_threads(1):
            if counted(cfg, "oracle_seeds"):
                ppo, curve, warm, mpc, info["oracle_choice"] = _best_oracle(cfg, task, human, learner, progress)
            else:
                ppo, curve, warm = _train(cfg, task, human, f_phi, progress)
    if ppo is None:  # a planner (teach.planner = mpc, or the whole-episode plan the Oracle's choice kept)
        kind = planner_kind("mpc")
        info["mpc"] = recorded(mpc)  # a planner stores its settings alone (those that count): it plans when evaluated
        summary = {"task": task.name, "baseline": cfg.baseline, "planner": kind.planner, "horizon": mpc.horizon}
    else:
        returns = [float(e["r"]) for e in ppo.ep_info_buffer] if ppo.ep_info_buffer else []
        training = {"timesteps": cfg.timesteps, "mean_return_last": _mean(returns), **({"warm_start": warm} if warm else {})}
        info.update(observation=observation_names(task), training=training)
        summary = {"task": task.name, "baseline": cfg.baseline, "planner": kind.planner, "timesteps": cfg.timesteps,
                   "mean_return_last": _mean(returns)}
    with store.writer(KIND, aid) as folder:
        if ppo is not None:
            assert curve is not None  # every trained PPO comes with its curve
            policy_io.write(folder, ppo, info)
            write_curve(folder, curve)
        else:
            policy_io.write_info(folder, {**info, "policy_type": kind.policy_type})
        art, _ = store.publish(
            folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, seed=cfg.seed, summary=summary, force=force
        )
    return StageResult(art, False, summary)


def _human(baseline: Baseline, task: Task, f_phi: FPhi | None, learner: LearnerConfig | None) -> HumanModel:
    """The model of the human the baseline's robot trains against (in the MDP an ensemble runs one member per episode)."""
    assert baseline.human is not None  # check_baseline let through trained baselines alone
    return human_model(baseline.human, task, f_phi=f_phi, learner=Learner(task, learner) if learner and baseline.reads_truth else None,
                       members=True)


def _train(
    cfg: TeachConfig, task: Task, human: HumanModel, f_phi: FPhi | None, progress: Progress | None
) -> tuple[PPO, dict[str, list[Any]], dict[str, Any] | None]:
    """The trained PPO, its training curve (one row per update) and what its warm start measured (None without one)."""
    # SB3 and the env take seconds to import: only a run that trains pays for them, not an up-to-date check
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecMonitor

    from midle_cli.teaching import TeachingVecEnv

    torch.manual_seed(cfg.seed)
    env = VecMonitor(TeachingVecEnv(task, human, cfg.alpha, cfg.n_envs, cfg.seed))
    ppo = PPO(
        "MlpPolicy", env, n_steps=cfg.n_steps, batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, learning_rate=cfg.learning_rate,
        gamma=cfg.gamma, ent_coef=cfg.ent_coef, policy_kwargs={"net_arch": list(cfg.net_arch)}, seed=cfg.seed, device="cpu", verbose=0,
    )
    ppo.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default logger leaves an empty SB3-<time> folder in /tmp per run
    warm = _warm_start(cfg, task, human, f_phi, ppo) if cfg.warm_start == "mpc" else None
    curve = _curve_callback(task.steps)
    callbacks = [curve] + ([_progress_callback(progress, cfg.timesteps, cfg.n_steps * cfg.n_envs)] if progress else [])
    ppo.learn(total_timesteps=cfg.timesteps, callback=callbacks)
    return ppo, curve.rows, warm


def _best_oracle(
    cfg: TeachConfig, task: Task, human: HumanModel, learner: LearnerConfig | None, progress: Progress | None
) -> tuple[PPO | None, dict[str, list[Any]] | None, dict[str, Any] | None, PlannerSettings, dict[str, Any]]:
    """teach.oracle_seeds PPO seeds and the whole-episode planner, scored on held-out people (teaching/oracle_choice.py).

    Returns the best PPO with its curve and warm start (None where the planner won), the planner's settings and the choice.
    """
    assert learner is not None  # run refused an oracle without a true learner
    trained = []
    for k in range(cfg.oracle_seeds):
        seed = cfg.seed + k * ORACLE_SEED_STRIDE
        trained.append((seed, *_train(dataclasses.replace(cfg, seed=seed), task, human, None, progress)))
    candidates = [Candidate({"planner": "ppo", "seed": seed}, _acting(task, ppo, human)) for seed, ppo, _, _ in trained]
    whole = dataclasses.replace(cfg.mpc, horizon=task.steps)  # a plan as long as the episode
    not_planned = None
    try:
        planner = Planner(task, human, whole, cfg.alpha)
        candidates.append(Candidate({"planner": "mpc", "mpc": recorded(whole)},
                                    lambda theta0: PlanningRobot(planner, human.begin(theta0))))
    except UsageError as e:  # e.g. adam through a learner whose step has no usable derivative
        not_planned = str(e)
    best, choice = choose(task, Learner(task, learner), candidates, cfg.alpha, cfg.seed)
    if not_planned:
        choice["not_planned"] = not_planned
    if best == len(trained):
        return None, None, None, whole, choice
    _, ppo, curve, warm = trained[best]
    return ppo, curve, warm, whole, choice


def _acting(task: Task, ppo: PPO, human: HumanModel) -> Callable[[torch.Tensor], PolicyRobot]:
    """A robot factory running PPO's deterministic policy, its model of the human started at each batch's theta_0."""
    act = deterministic(ppo.policy)
    return lambda theta0: PolicyRobot(task, act, human, human.begin(theta0))


def _warm_start(cfg: TeachConfig, task: Task, human: HumanModel, f_phi: FPhi | None, ppo: PPO) -> dict[str, Any]:
    """Clone the teach.mpc planner's rollouts in the same MDP into PPO's networks; returns what the cloning measured."""
    from midle_cli.teaching.warm_start import clone, planner_rollouts

    if f_phi is not None and f_phi.size > 1:
        raise UsageError("teach.warm_start=mpc plans through one f_phi, and this model is an ensemble; "
                         "fix: --set teach.warm_start=none, or fit with fit.ensemble=1")
    # the planner's MDP draws from streams of its own, so PPO's own episodes are not the ones it was shown
    draws = Draws.per_row(range(cfg.seed + WARM_START_STREAM_OFFSET, cfg.seed + WARM_START_STREAM_OFFSET + cfg.n_envs))
    demos = planner_rollouts(TeachingMDP(task, human, cfg.alpha, draws), Planner(task, human, cfg.mpc, cfg.alpha),
                             cfg.warm_start_episodes, cfg.gamma)
    fit = clone(ppo.policy, demos, cfg.warm_start_epochs, math.log(cfg.warm_start_std), cfg.seed, cfg.batch_size)
    return {"planner_return_mean": round(float(demos.episode_return.mean()), 6), "episodes": int(demos.episode_return.shape[0]),
            "steps": int(demos.obs.shape[0]), "action_mse": round(fit.action_mse, 6), "value_mse": round(fit.value_mse, 6)}


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 6) if values else None


def observation_names(task: Task) -> list[str]:
    """Names of the policy's observation entries."""
    state = [f"e{i}" for i in range(task.n)]
    return state + [f"theta:{n}" for n in task.layout.names] + [f"u_h{i}" for i in range(task.m)] + ["progress"]
