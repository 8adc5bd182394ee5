"""`midle fit`: infer f_phi, the dynamics of human learning, from demos (and score new demos)."""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Artifact, Store, model_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.recorded_task import task_of
from midle_cli.artifacts.task_record import TaskRecord, check_same_task
from midle_cli.config import FitConfig, resolve_stage
from midle_cli.corrections import RESPONSE_STREAM_OFFSET, heldout_episodes, other_robot
from midle_cli.errors import ArtifactError, InvalidInputError, UsageError
from midle_cli.identity import recorded
from midle_cli.learners import LearnerConfig
from midle_cli.model import FORMS, build_model, form_of
from midle_cli.model.belief import command_filter
from midle_cli.model.ensemble import ModelEnsemble, fit_members, spread
from midle_cli.model.fphi import FPhi, FPhiBase, ModelConfig
from midle_cli.model.response import sequence_response
from midle_cli.model.selection import choose, heldout_score, selection_block
from midle_cli.model.sequences import Sequences
from midle_cli.model.train import SHARED, TrainConfig, episode_theta_errors, evaluate, score, train
from midle_cli.model.trust import negative_gains
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs, loaded, model_task, to_sequences, torch_threads, trust_block
from midle_cli.tasks import Task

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


def model_config(task: Task, cfg: FitConfig) -> ModelConfig:
    """The model config these settings build on ``task`` (the confidence head's floor, 0 without the head)."""
    layout = task.layout
    return ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, d_model=cfg.d_model, n_heads=cfg.n_heads,
                       n_layers=cfg.n_layers, d_ff=cfg.d_ff, encoder_hidden=cfg.encoder_hidden, arch=cfg.arch,
                       confidence=cfg.confidence_floor if cfg.confidence else 0.0)


def _new_model(task: Task, cfg: FitConfig) -> FPhiBase:
    torch.manual_seed(cfg.seed)  # nn.Module initialisation draws from the global generator
    return build_model(model_config(task, cfg), task)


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
    # auto fine-tunes the parent's form
    wanted = dataclasses.replace(cfg, arch=model.cfg.arch) if cfg.chooses_form else cfg
    _check_parent(parent.id, model.cfg, model_config(task, wanted), wanted)
    for k in range(model.size):  # a form that reads the task follows these demos' task, whose constants may differ from the parent's
        model.member(k).use_task(task)
    return parent, model


def _check_parent(parent: str, has: ModelConfig, wanted: ModelConfig, cfg: FitConfig) -> None:
    """A usage error where the model to fine-tune is of another form or confidence head than these settings build."""
    form, wanted_form = has.arch, wanted.arch
    if form != wanted_form:
        raise UsageError(f"--init-from {parent}: the model's form is {form}, fit.arch is {wanted_form}; fix: --set fit.arch={form}")
    if has.confidence != wanted.confidence:
        head = f"a confidence head with floor {has.confidence}" if has.confidence else "no confidence head"
        fix = f"--set fit.confidence=true --set fit.confidence_floor={has.confidence}" if has.confidence else "--set fit.confidence=false"
        raise UsageError(f"--init-from {parent}: the model has {head}, fit.confidence is {str(cfg.confidence).lower()} "
                         f"(floor {cfg.confidence_floor}); fix: {fix}")


def model_inputs(store: Store, demos_id: str | Sequence[str], init_id: str | None) -> list[dict[str, str]]:
    """The input records of a model: the demos it is fitted to (one or more) and the model it starts from (if any), with their digests."""
    inputs = [store.input_record("demos", d, "demos") for d in ([demos_id] if isinstance(demos_id, str) else demos_id)]
    if init_id is not None:
        inputs.append(store.input_record(KIND, init_id, "init"))
    return inputs


def model_id(resolved: Resolved[FitConfig], store: Store, demos_id: str | Sequence[str], init_id: str | None = None) -> str:
    """Id of the model these settings fit to demos ``demos_id`` (one id or several; fine-tuning model ``init_id`` if given)."""
    return artifact_id(KIND, STAGE, resolved.identity(STAGE), model_inputs(store, demos_id, init_id), [])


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
    aid = artifact_id(KIND, STAGE, resolved.identity(STAGE), inputs, [])
    found = existing(store, KIND, aid, force)
    if found is not None:  # the id fixes the episodes chosen, so an up-to-date model needs no frames read
        return found
    data = demos_io.concatenate([demos_io.read(a.path) for a in demos_arts], [a.id for a in demos_arts])
    episodes = select_episodes(data, cfg.episodes_where, source)
    if len(episodes) < 2:
        raise InvalidInputError(f"{source}: {len(episodes)} episode(s) selected; fitting needs at least 2 (one held out for validation)")
    if model is not None and cfg.chooses_form:  # a fine-tune keeps its parent's form and start
        cfg = dataclasses.replace(cfg, arch=model.cfg.arch, start="episode" if _start_block(model, task) else SHARED)
    if progress:
        progress(0, _total(cfg))  # the bar shows its total while the sequences are built
    seq = to_sequences(data, episodes, task, source)
    if not cfg.chooses_form:
        form_of(cfg.arch).check(task, seq, source, cfg.arch)
    train_idx, val_idx = _split(len(episodes), cfg.val_fraction, cfg.seed)
    if cfg.start == "episode" and len(train_idx) < 2:
        raise InvalidInputError(f"{source}: fit.start=episode measures how far starts spread over the training episodes, and "
                                f"{len(train_idx)} is too few; fix: give demos of at least 3 episodes or --set fit.start=shared")
    train_seq, val_seq = seq.select(torch.tensor(train_idx)), seq.select(torch.tensor(val_idx))
    tcfg = TrainConfig(epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size, patience=cfg.patience, seed=cfg.seed, start=cfg.start)
    seconds: dict[str, float] = {}  # each candidate's wall time: differs run to run, so kept out of model.json and every id
    if cfg.chooses_form:
        (model, curve, best, members), selection = _select(cfg, task, seq, source, train_seq, val_seq, tcfg, progress, seconds)
    else:
        (model, curve, best, members), selection = _fit_model(cfg, task, model, train_seq, val_seq, tcfg, progress), None
    with torch_threads(1):  # like training: small batched tensors, whose hand-offs to a second thread cost more than they share
        _, _, per_episode = evaluate(model, task, val_seq)
        with torch.no_grad():
            err, ref = episode_theta_errors(score(model, task, val_seq), val_seq)
        response = response_score(model, task, data, cfg)
        trust = trust_block(task, model, data, episodes, seq, val_idx, command_filter(task, model, _start_block(model, task)))
    scores = per_episode.cpu().tolist()
    meta: dict[str, Any] = {
        "task": TaskRecord.of(task).to_json(),
        "theta_names": list(task.layout.names), "train": recorded(tcfg), "best_epoch": best,
        "episodes": {"train": [data.episodes["episode_index"][episodes[i]] for i in train_idx],
                     "validation": [data.episodes["episode_index"][episodes[i]] for i in val_idx]},
        "ood": {"quantile": cfg.ood_quantile, "threshold": float(np.quantile(scores, cfg.ood_quantile))},
        "response": response, "trust": trust,
    } | ({"ensemble": members} if members else {}) | _start_block(model, task) | ({"selection": selection} if selection else {})
    participants = [str(data.episodes["participant"][episodes[i]]) for i in val_idx]
    validation = {"episode_index": meta["episodes"]["validation"], "participant": participants, "loglik_per_step": scores,
                  "theta_error": err.tolist(), "theta_error_reference": ref.tolist()}
    summary = _summary(curve, best, task) | _response_summary(meta["response"]) | _ensemble_summary(members) | \
        {"trusted": trust["trusted"], "trust": trust["verdict"]} | _label(task) | _selection_summary(selection)
    with store.writer(KIND, aid) as folder:
        model_io.write(folder, model, meta, curve, validation)
        art, _ = store.publish(
            folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, seed=cfg.seed, summary=summary, force=force,
            measured={"fit_seconds": seconds} if seconds else None,
        )
    return StageResult(art, False, summary)


def _label(task: Task) -> dict[str, Any]:
    """The summary's robot label, for a task file's robot (`midle ls` shows it)."""
    label = getattr(task, "label", None)
    return {"label": label} if isinstance(label, str) else {}


def _start_block(model: FPhi, task: Task) -> dict[str, Any]:
    """model.json's start block where each training episode had a start of its own: their mean and spread per theta entry."""
    members = [model.member(k) for k in range(model.size)]
    starts = [m.episode_starts for m in members if m.episode_starts is not None]
    if not starts:
        return {}
    theta0 = torch.cat(starts)  # (members * E, d)
    names = task.layout.names
    return {"start": {"form": "episode", "episodes": int(starts[0].shape[0]),
                      "mean": dict(zip(names, theta0.mean(0).tolist())), "std": dict(zip(names, theta0.std(0).tolist()))}}


def _total(cfg: FitConfig) -> int:
    """Epochs the progress bar counts: every member of every candidate."""
    return cfg.epochs * cfg.ensemble * (len(cfg.candidates) if cfg.chooses_form else 1)


Fitted = tuple[FPhi, list[Any], int, "dict[str, Any] | None"]
"""f_phi, the (first member's) curve, its best epoch and the ensemble block."""


def _select(
    cfg: FitConfig, task: Task, seq: Sequences, source: str, train_seq: Sequences, val_seq: Sequences, tcfg: TrainConfig,
    progress: Progress | None, seconds: dict[str, float],
) -> tuple[Fitted, dict[str, Any]]:
    """fit.arch=auto: fit every candidate that applies, score each on the held-out episodes as the robot reads theta^, keep the best.

    Each candidate's fit time goes into ``seconds`` (the manifest's ``measured``), not into the selection block.
    """
    rows: list[dict[str, Any]] = []
    fits: list[Fitted | None] = []
    per = cfg.epochs * cfg.ensemble
    for k, name in enumerate(cfg.candidates):
        form = FORMS[name]
        row: dict[str, Any] = {"form": name, "start": "episode" if form.recurrent else SHARED}
        left_out = _left_out(form, cfg, task, seq, source)
        if left_out:
            rows.append(row | {"left_out": left_out})
            fits.append(None)
            continue
        c = dataclasses.replace(cfg, arch=name, start=row["start"])
        shown = (lambda done, total, text="", k=k, name=name: progress(k * per + done, per * len(cfg.candidates), f"{name} {text}")) \
            if progress else None
        began = time.perf_counter()
        fitted = _fit_model(c, task, None, train_seq, val_seq, dataclasses.replace(tcfg, start=c.start), shown)
        seconds[name] = round(time.perf_counter() - began, 2)
        model = fitted[0]
        with torch_threads(1):
            scored = heldout_score(model, task, val_seq, command_filter(task, model, _start_block(model, task)))
            _, (theta_error, _), _ = evaluate(model, task, val_seq)
        rows.append(row | {"heldout_loglik": scored.loglik, "read_by": scored.read_by, "best_epoch": fitted[2],
                           "theta_error": None if math.isnan(theta_error) else theta_error,
                           "gain_against_evidence": negative_gains(model, task.layout.names)})
        fits.append(fitted)
    if all(f is None for f in fits):
        reasons = "; ".join(f"{r['form']}: {r['left_out']}" for r in rows)
        raise InvalidInputError(f"{source}: no candidate of fit.candidates can fit these demos ({reasons}); fix: give fit.candidates "
                                "a form that applies to the task, e.g. transformer")
    chosen = choose([r.get("heldout_loglik", -math.inf) for r in rows])
    best = fits[chosen]
    assert best is not None  # choose() never picks a left-out candidate while a fitted one scores
    return best, selection_block(rows, chosen)


def _left_out(form: Any, cfg: FitConfig, task: Task, seq: Sequences, source: str) -> str | None:
    """Why a candidate cannot fit these demos under these settings, or None."""
    if cfg.confidence and not form.confidence:
        return "takes no confidence head"
    try:
        form.check(task, seq, source, form.name)
    except (InvalidInputError, UsageError) as exc:
        return str(exc).split("; fix:")[0]  # the reason alone: under auto the fix is the next candidate
    return None


def _selection_summary(selection: dict[str, Any] | None) -> dict[str, Any]:
    if selection is None:
        return {}
    return {"form": selection["chosen"], "form_reason": selection["reason"]}


def _fit_model(
    cfg: FitConfig, task: Task, parent: FPhi | None, train_seq: Sequences, val_seq: Sequences, tcfg: TrainConfig,
    progress: Progress | None,
) -> Fitted:
    """Train one model, or K ensemble members; returns f_phi, the (first member's) curve, its best epoch and the ensemble block."""
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; fix: --device cpu")
    device = torch.device(cfg.device)
    total = cfg.epochs * cfg.ensemble
    with torch.device(device), torch_threads(1):
        if cfg.ensemble == 1:
            if parent is not None and parent.size > 1:
                raise UsageError(f"--init-from: the model is an ensemble of {parent.size} members; fix: --set fit.ensemble={parent.size}")
            model = parent.member(0) if parent is not None else _new_model(task, cfg)
            if parent is None:
                model.set_feature_scale(train_seq)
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


def _member_factory(cfg: FitConfig, task: Task, parent: FPhi | None, train_seq: Sequences) -> Callable[[int], FPhiBase]:
    """Member k's starting model: fresh with seed + k, standardised on the whole training set, or a copy of the parent's."""
    if parent is not None and 1 < parent.size != cfg.ensemble:
        raise UsageError(f"--init-from: the model is an ensemble of {parent.size} members, fit.ensemble is {cfg.ensemble}; "
                         f"fix: --set fit.ensemble={parent.size} (or 1 member's parent for any K)")

    def make(k: int) -> FPhiBase:
        if parent is not None:
            return copy.deepcopy(parent.member(k if parent.size > 1 else 0))
        model = _new_model(task, dataclasses.replace(cfg, seed=cfg.seed + k))
        model.set_feature_scale(train_seq)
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
        traj = heldout_episodes(task, LearnerConfig.from_json(info["learner"]), robot, cfg.response_episodes, float(info["alpha"]), seed)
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
