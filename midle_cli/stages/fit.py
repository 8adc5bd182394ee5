"""`midle fit`: infer f_phi, the dynamics of human learning, from demos (and score new demos)."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store, model_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.task_record import TaskRecord, check_same_task, task_of
from midle_cli.config import FitConfig, resolve_stage
from midle_cli.corrections import RESPONSE_STREAM_OFFSET, heldout_episodes, other_robot
from midle_cli.errors import ArtifactError, InvalidInputError, UsageError
from midle_cli.learners import LearnerConfig
from midle_cli.model import (
    GRADIENT_ARCHS,
    BayesStepModel,
    FPhi,
    GradientRuleModel,
    LearningDynamicsModel,
    ModelConfig,
    ModelEnsemble,
    Sequences,
    TrainConfig,
    build_model,
    episode_theta_errors,
    evaluate,
    fit_members,
    goal_relative_predictor,
    score,
    set_feature_scale,
    spread,
    train,
)
from midle_cli.model.response import sequence_response
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs, loaded, model_task, to_sequences, torch_threads
from midle_cli.tasks import Task, TaskState

STAGE = "fit"
KIND = "model"
DemosRef = str | Artifact


def resolve_settings(store: Store, layers: Layers, demos: str | None) -> tuple[Resolved[FitConfig], Artifact]:
    """The stage's settings on the task the demos record, and the demos (loaded and verified here, once)."""
    art = store.load("demos", demos)
    return resolve_stage(FitConfig, layers, task_base=task_of("demos", art.path)), art


def select_episodes(data: demos_io.DemosData, where: tuple[str, ...], source: str) -> list[int]:
    """Positions of the episodes whose columns match every COLUMN=VALUE filter."""
    keep = list(range(data.num_episodes))
    for item in where:
        column, _, value = item.partition("=")
        if column not in data.episodes:
            columns = ", ".join(sorted(data.episodes))
            raise UsageError(f"--episodes-where {item}: {source} has no episode column '{column}'; columns: {columns}")
        keep = [i for i in keep if str(data.episodes[column][i]) == value]
    if not keep:
        raise InvalidInputError(f"{source}: no episode matches {' and '.join(where)}; fix: check the values with `midle show`")
    return keep


def _split(n: int, fraction: float, seed: int) -> tuple[list[int], list[int]]:
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed)).tolist()
    n_val = max(1, round(fraction * n))
    return sorted(order[n_val:]), sorted(order[:n_val])


def _new_model(task: Task, cfg: FitConfig) -> LearningDynamicsModel:
    layout = task.layout
    torch.manual_seed(cfg.seed)  # nn.Module initialisation draws from the global generator
    return build_model(ModelConfig(
        task.n, task.m, layout.low, layout.high, layout.simplex,
        d_model=cfg.d_model, n_heads=cfg.n_heads, n_layers=cfg.n_layers, d_ff=cfg.d_ff, encoder_hidden=cfg.encoder_hidden, arch=cfg.arch,
        confidence=_confidence(cfg),
    ), goal_relative_predictor(task) if cfg.arch in GRADIENT_ARCHS else None,
        task.goal_relative_evidence if cfg.arch == "bayes-step" else None)


def check_goal_frame(task: Task, seq: Sequences, source: str, arch: str = "gradient") -> None:
    """Refuse a gradient form of f_phi (fit.arch gradient, gradient-step) where the human's prediction differs in the goal's frame on these steps.

    f_phi's step features are relative to the goal, so the gradient form predicts x' - x_g from
    x - x_g; that equals the task's own prediction where the dynamics do not depend on where the
    goal is (the arm) or the goal is the origin (the lander).
    """
    fix = "fix: --set fit.arch=rule"
    theta = torch.tensor([(lo + hi) / 2 for lo, hi in zip(task.layout.low, task.layout.high)], dtype=torch.float64)
    x, u_h, goal = seq.x[seq.mask], seq.u_h[seq.mask], seq.goal[seq.mask]
    theta = theta.expand(x.shape[0], -1)
    try:
        absolute = task.predict(theta, TaskState(x, torch.zeros(x.shape[0], dtype=torch.long), goal), u_h) - goal
    except NotImplementedError:
        raise UsageError(f"fit.arch={arch}: in task {task.name} theta does not enter the human's prediction of the next state, "
                         f"so there is no prediction error to follow; {fix}") from None
    gap = float((absolute - goal_relative_predictor(task)(theta, x - goal, u_h)).abs().max()) if x.shape[0] else 0.0
    if gap > 1e-9:
        raise UsageError(f"fit.arch={arch}: {source}: task {task.name}'s prediction of the next state depends on where the goal is "
                         f"(it moves by {gap:.3g} in the goal's frame), which f_phi's goal-relative steps do not show; {fix}")


def check_evidence_frame(task: Task, seq: Sequences, source: str) -> None:
    """Refuse fit.arch = bayes-step where theta is not a belief over a finite set or the demos' goal is not the task's one goal.

    The form reads the executed command back from each goal-relative step, which needs the goal itself.
    """
    fix = "fix: --set fit.arch=rule"
    try:
        task.theta_set()
        goal = task.frame_goal()
    except NotImplementedError:
        raise UsageError(f"fit.arch=bayes-step: task {task.name}'s human is not a Bayesian learner over a finite set of thetas with one "
                         f"goal; {fix}") from None
    gap = float((seq.goal[seq.mask] - goal).abs().max()) if bool(seq.mask.any()) else 0.0
    if gap > 1e-5:  # demos store positions in float32
        raise UsageError(f"fit.arch=bayes-step: {source}: the demos' goal moves {gap:.3g} from task {task.name}'s one goal "
                         f"{goal.tolist()}; {fix}")


def _confidence(cfg: FitConfig) -> float:
    """ModelConfig.confidence of these settings: the head's floor, 0 without the head."""
    return cfg.confidence_floor if cfg.confidence else 0.0


def _parent_model(store: Store, ref: str, task: Task, cfg: FitConfig) -> tuple[Artifact, FPhi]:
    try:
        parent = store.load(KIND, ref)
    except ArtifactError:
        for kind in ("demos", "policy", "evaluation", "report"):
            if any(i.startswith(ref) for i in store.ids(kind)):
                hint = "fix: give a model artifact (`midle ls --kind model`)"
                raise ArtifactError(f"--init-from {ref} is a {kind} artifact; {hint}") from None
        raise
    model, meta = model_io.read(parent.path)
    if meta["task"]["name"] != task.name or tuple(meta["theta_names"]) != task.layout.names:
        raise InvalidInputError(
            f"--init-from {parent.id}: the model was fitted to {meta['task']['name']} with theta {meta['theta_names']}, "
            f"these demos are {task.name} with theta {list(task.layout.names)}; fix: start from a model of the same task"
        )
    check_same_task(task, TaskRecord.from_json(meta["task"], f"model {parent.id}"), f"--init-from {parent.id}", shape_only=True,
                    fix="start from a model of a task of the same sizes and theta bounds")
    if model.cfg.arch != cfg.arch:
        raise UsageError(f"--init-from {parent.id}: the model's form is {model.cfg.arch}, fit.arch is {cfg.arch}; "
                         f"fix: --set fit.arch={model.cfg.arch}")
    if model.cfg.confidence != _confidence(cfg):
        has = f"a confidence head with floor {model.cfg.confidence}" if model.cfg.confidence else "no confidence head"
        fix = f"--set fit.confidence=true --set fit.confidence_floor={model.cfg.confidence}" if model.cfg.confidence else \
            "--set fit.confidence=false"
        raise UsageError(f"--init-from {parent.id}: the model has {has}, fit.confidence is {str(cfg.confidence).lower()} "
                         f"(floor {cfg.confidence_floor}); fix: {fix}")
    for part in model.modules():  # the gradient and Bayes forms follow these demos' task, whose constants may differ from the parent's
        if isinstance(part, GradientRuleModel):
            part.predictor = goal_relative_predictor(task)
        elif isinstance(part, BayesStepModel):
            part.evidence = task.goal_relative_evidence
    return parent, model


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; fix: --device cpu")
    return torch.device(name)


def model_inputs(store: Store, demos_id: str | Sequence[str], init_id: str | None) -> list[dict[str, str]]:
    """The input records of a model: the demos it is fitted to (one or more) and the model it starts from (if any), with their digests."""
    inputs = [store.input_record("demos", d, "demos") for d in ([demos_id] if isinstance(demos_id, str) else demos_id)]
    if init_id is not None:
        inputs.append(store.input_record(KIND, init_id, "init"))
    return inputs


def model_id(resolved: Resolved[FitConfig], store: Store, demos_id: str | Sequence[str], init_id: str | None = None) -> str:
    """Id of the model these settings fit to demos ``demos_id`` (one id or several; fine-tuning model ``init_id`` if given)."""
    return artifact_id(KIND, STAGE, _identity(resolved.as_dict(STAGE)), model_inputs(store, demos_id, init_id), [])


@holds_inputs
def run(
    resolved: Resolved[FitConfig], store: Store, *, demos: DemosRef | list[DemosRef] | None = None, init_from: str | None = None,
    force: bool = False, progress: Progress | None = None,
) -> StageResult:
    """Fit f_phi to one or more demos artifacts (their episodes pooled) and publish a model artifact (or find it up to date)."""
    cfg, task = resolved.stage, resolved.task
    refs: list[DemosRef] | list[DemosRef | None] = demos if isinstance(demos, list) else [demos]
    demos_arts = [loaded(store, "demos", d) for d in refs]
    source = "demos " + " + ".join(a.id for a in demos_arts)
    if cfg.task is not None and cfg.task != task.name:
        raise InvalidInputError(f"{source} were recorded for task {task.name}, not {cfg.task}; fix: drop --task or give {cfg.task} demos")
    parent, model = _parent_model(store, init_from, task, cfg) if init_from else (None, None)
    inputs = model_inputs(store, [a.id for a in demos_arts], parent.id if parent else None)
    config = resolved.as_dict(STAGE)
    aid = artifact_id(KIND, STAGE, _identity(config), inputs, [])
    found = existing(store, KIND, aid, force)
    if found is not None:  # the id fixes the episodes chosen, so an up-to-date model needs no frames read
        return found
    data = demos_io.concatenate([demos_io.read(a.path) for a in demos_arts], [a.id for a in demos_arts])
    episodes = select_episodes(data, cfg.episodes_where, source)
    if len(episodes) < 2:
        raise InvalidInputError(f"{source}: {len(episodes)} episode(s) selected; fitting needs at least 2 (one held out for validation)")
    if progress:
        progress(0, cfg.epochs * cfg.ensemble)  # the bar shows its total while the sequences are built
    seq = to_sequences(data, episodes, task, source)
    if cfg.arch in GRADIENT_ARCHS:
        check_goal_frame(task, seq, source, cfg.arch)
    if cfg.arch == "bayes-step":
        check_evidence_frame(task, seq, source)
    train_idx, val_idx = _split(len(episodes), cfg.val_fraction, cfg.seed)
    if cfg.start == "episode" and len(train_idx) < 2:
        raise InvalidInputError(f"{source}: fit.start=episode measures how far starts spread over the training episodes, and "
                                f"{len(train_idx)} is too few; fix: give demos of at least 3 episodes or --set fit.start=shared")
    train_seq, val_seq = seq.select(torch.tensor(train_idx)), seq.select(torch.tensor(val_idx))
    tcfg = TrainConfig(epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size, patience=cfg.patience, seed=cfg.seed, start=cfg.start)
    model, curve, best, members = _fit_model(cfg, task, model, train_seq, val_seq, tcfg, progress)
    with torch_threads(1):  # like training: small batched tensors, whose hand-offs to a second thread cost more than they share
        _, _, per_episode = evaluate(model, task, val_seq)
        with torch.no_grad():
            err, ref = episode_theta_errors(score(model, task, val_seq), val_seq)
        response = response_score(model, task, data, cfg)
    scores = per_episode.cpu().tolist()
    meta: dict[str, Any] = {
        "task": TaskRecord.of(task).to_json(),
        "theta_names": list(task.layout.names), "train": _train_block(tcfg), "best_epoch": best,
        "episodes": {"train": [data.episodes["episode_index"][episodes[i]] for i in train_idx],
                     "validation": [data.episodes["episode_index"][episodes[i]] for i in val_idx]},
        "ood": {"quantile": cfg.ood_quantile, "threshold": float(np.quantile(scores, cfg.ood_quantile))},
        "response": response,
    } | ({"ensemble": members} if members else {}) | _start_block(model, task)
    participants = [str(data.episodes["participant"][episodes[i]]) for i in val_idx]
    validation = {"episode_index": meta["episodes"]["validation"], "participant": participants, "loglik_per_step": scores,
                  "theta_error": err.tolist(), "theta_error_reference": ref.tolist()}
    summary = _summary(curve, best, task) | _response_summary(meta["response"]) | _ensemble_summary(members)
    with store.writer(KIND, aid) as folder:
        model_io.write(folder, model, meta, curve, validation)
        art, _ = store.publish(
            folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, seed=cfg.seed, summary=summary, force=force
        )
    return StageResult(art, False, summary)


def _train_block(tcfg: TrainConfig) -> dict[str, Any]:
    """model.json's train block: a shared start keeps the block of models made before fit.start existed."""
    block = dataclasses.asdict(tcfg)
    if block["start"] == "shared":
        del block["start"]
    return block


def _start_block(model: FPhi, task: Task) -> dict[str, Any]:
    """model.json's start block where each training episode had a start of its own: their mean and spread per theta entry."""
    members = [model.member(k) for k in range(model.size)] if isinstance(model, ModelEnsemble) else [model]
    starts = [m.episode_starts for m in members if m.episode_starts is not None]
    if not starts:
        return {}
    theta0 = torch.cat(starts)  # (members * E, d)
    names = task.layout.names
    return {"start": {"form": "episode", "episodes": int(starts[0].shape[0]),
                      "mean": dict(zip(names, theta0.mean(0).tolist())), "std": dict(zip(names, theta0.std(0).tolist()))}}


def _identity(config: dict[str, Any]) -> dict[str, Any]:
    """The settings an id hashes: one model (fit.ensemble = 1), no confidence head and a shared start keep the id they had before
    any of them existed."""
    fit = config[STAGE]
    dropped = set() if fit.get("ensemble", 1) != 1 else {"ensemble"}
    if fit.get("start", "shared") == "shared":
        dropped |= {"start"}
    if not fit.get("confidence", False):
        dropped |= {"confidence", "confidence_floor"}
    return {**config, STAGE: {k: v for k, v in fit.items() if k not in dropped}}


def _fit_model(
    cfg: FitConfig, task: Task, parent: FPhi | None, train_seq: Sequences, val_seq: Sequences, tcfg: TrainConfig,
    progress: Progress | None,
) -> tuple[FPhi, list[Any], int, dict[str, Any] | None]:
    """Train one model, or K ensemble members; returns f_phi, the (first member's) curve, its best epoch and the ensemble block."""
    device = _device(cfg.device)
    total = cfg.epochs * cfg.ensemble
    with torch.device(device), torch_threads(1):
        if cfg.ensemble == 1:
            if isinstance(parent, ModelEnsemble):
                raise UsageError(f"--init-from: the model is an ensemble of {parent.size} members; fix: --set fit.ensemble={parent.size}")
            model = parent if parent is not None else _new_model(task, cfg)
            if parent is None:
                set_feature_scale(model, train_seq)
            report = (lambda r: progress(r.epoch, total, _describe(r))) if progress else None
            model.to(device)
            _, curve, best = train(model, task, _to(train_seq, device), _to(val_seq, device), tcfg, report)
            return model.cpu(), curve, best, None
        make = _member_factory(cfg, task, parent, train_seq)
        member_report = (lambda k, r: progress(k * cfg.epochs + r.epoch, total, f"member {k + 1}/{cfg.ensemble} {_describe(r)}")) \
            if progress else None
        ensemble, curves, bests = fit_members(lambda k: make(k).to(device), task, _to(train_seq, device), _to(val_seq, device), tcfg,
                                              cfg.ensemble, member_report)
    ensemble.cpu()
    return ensemble, curves[0], bests[0], _ensemble_block(ensemble, task, val_seq, curves, bests, cfg.seed)


def _member_factory(cfg: FitConfig, task: Task, parent: FPhi | None, train_seq: Sequences) -> Callable[[int], LearningDynamicsModel]:
    """Member k's starting model: fresh with seed + k, standardised on the whole training set, or a copy of the parent's."""
    if isinstance(parent, ModelEnsemble) and parent.size != cfg.ensemble:
        raise UsageError(f"--init-from: the model is an ensemble of {parent.size} members, fit.ensemble is {cfg.ensemble}; "
                         f"fix: --set fit.ensemble={parent.size} (or 1 member's parent for any K)")

    def make(k: int) -> LearningDynamicsModel:
        if isinstance(parent, ModelEnsemble):
            return copy.deepcopy(parent.member(k))
        if parent is not None:
            return copy.deepcopy(parent)
        model = _new_model(task, dataclasses.replace(cfg, seed=cfg.seed + k))
        set_feature_scale(model, train_seq)
        return model

    return make


def _ensemble_block(
    ensemble: ModelEnsemble, task: Task, val_seq: Sequences, curves: list[list[Any]], bests: list[int], seed: int
) -> dict[str, Any]:
    """model.json's ensemble block: members, their seeds and best epochs, and their disagreement on the validation episodes."""
    with torch.no_grad():
        steps = ensemble.features(val_seq.x, val_seq.u_h, val_seq.x_next, val_seq.goal)
        per_frame = spread(ensemble.member_thetas(steps)[:, :, :-1])[val_seq.mask]  # (frames, d): members' std of theta^_t
    return {"members": ensemble.size, "resample": "bootstrap of the training episodes", "seeds": [seed + k for k in range(ensemble.size)],
            "best_epochs": bests, "member_val_loglik": [c[b].val_loglik for c, b in zip(curves, bests)],
            "disagreement": dict(zip(task.layout.names, per_frame.mean(0).tolist()))}


def _ensemble_summary(members: dict[str, Any] | None) -> dict[str, Any]:
    if members is None:
        return {}
    return {"ensemble": members["members"], "disagreement_max": round(max(members["disagreement"].values()), 6)}


def response_score(model: FPhi, task: Task, data: demos_io.DemosData, cfg: FitConfig) -> dict[str, Any] | None:
    """f_phi's response metric on held-out episodes of another robot, simulated with the demos' learner; None without one."""
    info = data.midle
    if cfg.response_episodes == 0 or not info.get("learner") or "learner.theta" not in data.frames or info.get("alpha") is None:
        return None  # ingested demos: no simulated learner to hold episodes out from
    demos_robot = str(info.get("robot") or "noise")  # demos made before simulate.robot existed used white noise
    robot = other_robot(demos_robot) if cfg.response_robot == "auto" else cfg.response_robot
    seed = int(data.episodes["seed"][0])
    with torch_threads(1):  # a batched Cholesky of 50 3x3 matrices took 4.7 ms on 2 threads, 6.5 us on 1 (load 5)
        traj = heldout_episodes(task, LearnerConfig(**info["learner"]), robot, cfg.response_episodes, float(info["alpha"]), seed)
        mask = torch.ones(traj.x.shape[:2], dtype=torch.bool)
        seq = Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, mask, traj.theta)
        with torch.no_grad():
            theta_hat = score(model, task, seq).theta
    names, theta_hat = task.layout.with_implied(theta_hat)  # a belief's last probability (b_3) is scored too
    r = sequence_response(theta_hat, seq._replace(theta=task.layout.with_implied(traj.theta)[1]))
    return {"robot": robot, "demos_robot": demos_robot, "episodes": r.episodes, "seed": seed + RESPONSE_STREAM_OFFSET,
            "slope": dict(zip(names, r.slope)), "correlation": dict(zip(names, r.correlation))}


def _response_summary(response: dict[str, Any] | None) -> dict[str, Any]:
    if response is None:
        return {}
    return {"response_slope_min": round(min(response["slope"].values()), 6),
            "response_correlation_min": round(min(response["correlation"].values()), 6)}


def _to(seq: Sequences, device: torch.device) -> Sequences:
    return Sequences._make(None if v is None else v.to(device) for v in seq)


def _describe(r: Any) -> str:
    err = "" if r.theta_error != r.theta_error else f" theta err {r.theta_error:.3f}"
    return f"epoch {r.epoch} train {r.train_loglik:.3f} val {r.val_loglik:.3f}{err}"


def _summary(curve: list[Any], best: int, task: Task) -> dict[str, Any]:
    c0, cb = curve[0], curve[best]
    out: dict[str, Any] = {"task": task.name, "epochs": len(curve) - 1, "best_epoch": best,
                           "val_loglik_epoch0": round(c0.val_loglik, 6), "val_loglik_best": round(cb.val_loglik, 6)}
    if cb.theta_error == cb.theta_error:  # ground truth known
        out.update(theta_error_epoch0=round(c0.theta_error, 6), theta_error_best=round(cb.theta_error, 6),
                   theta_error_reference_best=round(cb.theta_error_reference, 6))
    return out


def score_only(store: Store, model_ref: str | None, demos_ref: str | None) -> dict[str, Any]:
    """Score demos under a fitted model and flag episodes below its out-of-distribution threshold."""
    model_art = store.load(KIND, model_ref)
    model, meta = model_io.read(model_art.path)
    demos_art = store.load("demos", demos_ref)
    data = demos_io.read(demos_art.path)
    task = model_task(meta)
    if data.midle["task"]["name"] != task.name:
        raise InvalidInputError(f"demos {demos_art.id} are {data.midle['task']['name']}, model {model_art.id} was fitted to {task.name}")
    seq = to_sequences(data, list(range(data.num_episodes)), task, f"demos {demos_art.id}")
    _, _, per_episode = evaluate(model, task, seq)
    threshold = float(meta["ood"]["threshold"])
    rows = [{"episode_index": int(data.episodes["episode_index"][i]), "participant": str(data.episodes["participant"][i]),
             "loglik_per_step": float(v), "out_of_distribution": bool(v < threshold)} for i, v in enumerate(per_episode.tolist())]
    return {"model": model_art.id, "demos": demos_art.id, "quantile": meta["ood"]["quantile"], "threshold": threshold,
            "flagged": sum(r["out_of_distribution"] for r in rows), "episodes": rows}
