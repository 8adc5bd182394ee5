"""`midle predict`: f_phi's estimate theta^_t and the log-likelihood of uH_t for every frame of a demos artifact."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Store, model_io, predictions_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.recorded_task import task_of
from midle_cli.artifacts.task_record import check_same_task
from midle_cli.errors import InvalidInputError
from midle_cli.model import FPhi, score, spread
from midle_cli.model.belief import CommandFilter, command_filter, filtered_thetas
from midle_cli.stages.common import StageResult, existing, model_task, to_sequences, torch_threads, trust_block
from midle_cli.tasks import checks

STAGE = "predict"
KIND = "predictions"


def predictions_id(store: Store, model_id: str, demos_id: str) -> str:
    """Id of the predictions of model ``model_id`` on demos ``demos_id`` (their ids and contents, and the code version alone)."""
    return artifact_id(KIND, STAGE, {STAGE: {}}, _inputs(store, model_id, demos_id), [])


def _inputs(store: Store, model_id: str, demos_id: str) -> list[dict[str, str]]:
    return [store.input_record("model", model_id, "model"), store.input_record("demos", demos_id, "demos")]


def run(store: Store, *, model: str | None = None, demos: str | None = None, force: bool = False) -> StageResult:
    """Predict theta^_t for every frame of the demos under the model and publish a predictions artifact."""
    with store.holding():  # gc keeps the model and demos while they are read
        return _run(store, model, demos, force)


def _run(store: Store, model: str | None, demos: str | None, force: bool) -> StageResult:
    model_art, demos_art = store.load("model", model), store.load("demos", demos)
    aid = predictions_id(store, model_art.id, demos_art.id)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    net, meta = model_io.read(model_art.path)
    task = model_task(meta)
    data = demos_io.read(demos_art.path)
    recorded = data.midle["task"]["name"]
    if recorded != task.name:
        raise InvalidInputError(f"demos {demos_art.id} are {recorded}, model {model_art.id} was fitted to {task.name}; "
                                f"fix: give demos of {task.name} or a model fitted to {recorded}")
    check_same_task(task, task_of("demos", demos_art.path), f"demos {demos_art.id}",
                    fix=f"give demos of the task model {model_art.id} was fitted to, or a model fitted to these demos")
    columns, info = predict_frames(net, task, data, f"demos {demos_art.id}", command_filter(task, net, meta),
                                   _heldout(model_art.manifest, meta, data, demos_art.id))
    info.update(model=model_art.id, demos=demos_art.id)
    with store.writer(KIND, aid) as folder:
        summary = predictions_io.write(folder, columns, info)
        art, _ = store.publish(folder, kind=KIND, id=aid, stage=STAGE, config={STAGE: {}}, inputs=_inputs(store, model_art.id, demos_art.id),
                               seed=0, summary=summary, force=force)
    return StageResult(art, False, summary)


def _heldout(manifest: dict[str, Any], meta: dict[str, Any], data: demos_io.DemosData, demos_id: str) -> list[int] | None:
    """Positions of the episodes the model did not see: its validation episodes on the demos it was fitted to alone, else all."""
    fitted = [i["id"] for i in manifest.get("inputs", []) if i.get("role") == "demos"]
    if fitted != [demos_id]:
        return None
    index = list(data.episodes["episode_index"])
    return [index.index(e) for e in meta.get("episodes", {}).get("validation", []) if e in index] or None


def predict_frames(net: FPhi, task: Any, data: demos_io.DemosData, source: str,
                   belief: CommandFilter | None = None, heldout: list[int] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The predictions columns (one row per demos frame, in its order) and the info block.

    With a ``belief`` (a model fitted with a start per episode) ``theta_filtered`` also holds what the robot's command
    filter believes at each frame (teach.belief = filter). ``heldout`` (positions of episodes the model did not see; None:
    all) are the ones the trust block judges it on.
    """
    episodes = list(range(data.num_episodes))
    seq = to_sequences(data, episodes, task, source)
    with torch.no_grad(), torch_threads(1):
        scores = score(net, task, seq)
    m = seq.mask
    lengths = [int(v) for v in data.episodes["length"]]
    columns: dict[str, Any] = {
        "episode_index": np.repeat(np.asarray(data.episodes["episode_index"], dtype=np.int64), lengths),
        "frame_index": np.concatenate([np.arange(k) for k in lengths]).astype(np.int64),
        "participant": [str(p) for p, k in zip(data.episodes["participant"], lengths) for _ in range(k)],
        "condition": [str(c) for c, k in zip(data.episodes["condition"], lengths) for _ in range(k)],
        "theta_hat": scores.theta[m].numpy(), "loglik": scores.loglik[m].numpy(),
    }
    if belief is not None:
        with torch.no_grad(), torch_threads(1):
            columns["theta_filtered"] = filtered_thetas(belief, seq)[m].numpy()
    if scores.scale is not None:  # a confidence head: the rationality each command was scored at
        columns["beta_hat"] = (task.beta * scores.scale[m]).numpy()
    members = net.size
    if members > 1:  # the mean is theta_hat; the members' spread says how sure the fit is of it
        with torch.no_grad(), torch_threads(1):
            steps = net.features(seq.x, seq.u_h, seq.x_next, seq.goal)
            columns["theta_hat_std"] = spread(net.member_thetas(steps)[:, :, :-1])[m].numpy()
    error = math.nan
    if seq.theta is not None:
        columns["theta"] = seq.theta[m].numpy()
        error = float((scores.theta[m] - seq.theta[m]).abs().mean())
    info = {"task": task.name, "theta_names": list(task.layout.names), "frames": int(m.sum()), "episodes": len(episodes),
            "mean_loglik": float(scores.loglik[m].mean()), "theta_error": None if math.isnan(error) else error, "ensemble": members}
    if "theta_filtered" in columns and "theta" in columns:
        info["theta_error_filtered"] = float(np.abs(columns["theta_filtered"] - columns["theta"]).mean())
    if "theta_hat_std" in columns:
        info["theta_hat_std_mean"] = dict(zip(task.layout.names, columns["theta_hat_std"].mean(0).tolist()))
    f = data.frames
    constant, reference, chosen = checks.constant_reference(task, f["observation.state"], f["observation.goal"], f["action"],
                                                            columns["theta_hat"])
    worse = checks.worse_than_constant(columns["loglik"], reference, lengths)
    info.update(constant_theta=constant, constant_theta_is=chosen, constant_mean_loglik=float(reference.mean()),
                worse_than_constant=[int(e) for e, bad in zip(data.episodes["episode_index"], worse) if bad])
    with torch_threads(1):
        info["trust"] = trust_block(task, net, data, episodes, seq, heldout if heldout is not None else episodes, belief, scores)
    return columns, info
