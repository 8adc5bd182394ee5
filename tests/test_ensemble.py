"""Ensembles of f_phi: the core module (mean, spread, per-episode members), `fit --ensemble`, predict and teach with one."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import invoke, run_json

from midle_cli.artifacts import Store, model_io, predictions_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.draws import Draws
from midle_cli.model import ModelConfig, ModelEnsemble
from midle_cli.model.ensemble import bootstrap
from midle_cli.model.forms.transformer import TransformerForm
from midle_cli.stages import fit as fit_stage
from midle_cli.stages.common import model_task
from midle_cli.tasks import TASKS
from midle_cli.teaching import TeachingMDP, TeachingVecEnv, human_model


def member(task, seed: int) -> TransformerForm:
    layout = task.layout
    torch.manual_seed(seed)
    model = TransformerForm(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, d_model=16, d_ff=32,
                                              encoder_hidden=16))
    for p in model.head.parameters():  # an untrained head outputs nearly the middle of the bounds for every seed: spread them
        p.data.normal_(0.0, 0.5)
    return model.eval()


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ens") / "store"
    run_json("simulate", "--episodes", "12", "--steps", "8", "--store", str(root))
    run_json("fit", "--epochs", "2", "--store", str(root))
    run_json("fit", "--epochs", "2", "--ensemble", "3", "--store", str(root))
    return root


def models(store: Path) -> tuple:
    st = Store(store)
    ids = st.ids("model")
    arts = [st.resolve("model", i) for i in ids]
    single = next(a for a in arts if "ensemble" not in model_io.read_meta(a.path))
    ens = next(a for a in arts if "ensemble" in model_io.read_meta(a.path))
    return single, ens


def test_the_ensemble_answers_as_the_mean_of_its_members_in_every_call() -> None:
    task = TASKS["lunar-lander"]()
    members = [member(task, s) for s in range(3)]
    ens = ModelEnsemble(members)
    g = torch.Generator().manual_seed(0)
    x, u_h, x_next, goal = (torch.randn(4, 6, k, generator=g, dtype=torch.float64) for k in (2, 1, 2, 2))
    steps = ens.features(x, u_h, x_next, goal)
    with torch.no_grad():
        each = [m(steps) for m in members]  # (B, T + 1, d) per member
        assert torch.allclose(ens(steps), sum(each) / 3, atol=1e-12)
        theta, cache = ens.begin(4)
        online = [theta]
        for t in range(6):
            theta, cache = ens.advance(cache, steps[:, t])
            online.append(theta)
    assert torch.allclose(torch.stack(online, 1), sum(each) / 3, atol=1e-5)  # the cached step-by-step path gives the same thetas
    assert not torch.allclose(each[0], each[1], atol=1e-3)


def test_an_ensemble_of_one_member_is_that_member() -> None:
    task = TASKS["robot-arm"]()
    one = member(task, 4)
    steps = torch.randn(3, 5, one.cfg.step_features, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(ModelEnsemble([one])(steps), one(steps))


def test_bootstrap_resamples_with_replacement_from_each_members_own_stream() -> None:
    a, b = bootstrap(40, 0, 0), bootstrap(40, 0, 1)
    assert torch.equal(a, bootstrap(40, 0, 0)) and not torch.equal(a, b)
    assert a.min() >= 0 and a.max() < 40 and len(a) == 40 and len(set(a.tolist())) < 40  # some episodes twice, some left out


def test_fit_ensemble_1_is_the_plain_fit_with_the_id_of_before(store: Path, tmp_path: Path) -> None:
    single, _ = models(store)
    copy = tmp_path / "s"
    shutil.copytree(store, copy)
    out = run_json("fit", "--epochs", "2", "--ensemble", "1", "--store", str(copy), "--demos", single.manifest["inputs"][0]["id"],
                "--force")
    assert out["artifact"]["id"] == single.id
    assert (Path(out["artifact"]["path"]) / "weights.pt").read_bytes() == (single.path / "weights.pt").read_bytes()
    assert (Path(out["artifact"]["path"]) / "model.json").read_bytes() == (single.path / "model.json").read_bytes()
    config = json.loads(json.dumps(single.manifest["config"]))
    for key in ("ensemble", "confidence", "confidence_floor", "start", "candidates"):  # as before ensembles, the head, starts and auto
        del config["fit"][key]
    inputs = [{k: i[k] for k in ("kind", "id", "role", "digest")} for i in single.manifest["inputs"]]
    assert artifact_id("model", "fit", config, inputs, []) == single.id


def test_fit_ensemble_members_differ_and_model_json_describes_them(store: Path) -> None:
    _, ens_art = models(store)
    net, meta = model_io.read(ens_art.path)
    assert isinstance(net, ModelEnsemble) and net.size == 3
    block = meta["ensemble"]
    assert block["members"] == 3 and block["seeds"] == [0, 1, 2] and len(block["best_epochs"]) == 3
    weights = [torch.cat([p.flatten() for p in net.member(k).parameters()]) for k in range(3)]
    assert all(not torch.allclose(weights[i], weights[j]) for i, j in ((0, 1), (0, 2), (1, 2)))
    for k in range(1, 3):  # one standardisation of the features for every member
        assert torch.equal(net.member(k).feature_mean, net.member(0).feature_mean)
    state = torch.load(ens_art.path / "weights.pt", weights_only=True)
    assert {key.split(".")[1] for key in state} == {"0", "1", "2"} and all(key.startswith("members.") for key in state)
    # disagreement: the members' population std of theta^_t over the validation frames, recomputed with numpy
    data = demos_io.read(Store(store).resolve("demos").path)
    task = model_task(meta)
    val = [data.episodes["episode_index"].index(e) for e in meta["episodes"]["validation"]]
    seq = fit_stage.to_sequences(data, val, task, "demos")
    with torch.no_grad():
        steps = net.features(seq.x, seq.u_h, seq.x_next, seq.goal)
        each = np.stack([net.member(k)(steps)[:, :-1].numpy() for k in range(3)])  # (K, B, T, d)
    expected = each.std(axis=0)[seq.mask.numpy()].mean(0)
    assert np.allclose(list(block["disagreement"].values()), expected, rtol=1e-6)
    assert ens_art.manifest["summary"]["ensemble"] == 3


def test_predict_with_an_ensemble_gives_the_members_mean_and_spread(store: Path) -> None:
    _, ens_art = models(store)
    st = Store(store)
    run_json("predict", "--model", ens_art.id, "--store", str(store))
    pred = predictions_io.read(st.resolve("predictions").path)
    frames = pred.frames.to_pydict()
    net, _ = model_io.read(ens_art.path)
    data = demos_io.read(st.resolve("demos").path)
    E, T = data.num_episodes, 8
    col = lambda c: torch.as_tensor(np.asarray(data.frames[c], dtype=np.float64)).reshape(E, T, -1)  # noqa: E731
    with torch.no_grad():
        steps = net.features(col("observation.state"), col("action"), col("observation.next_state"), col("observation.goal"))
        each = np.stack([net.member(k)(steps)[:, :-1].reshape(E * T, -1).numpy() for k in range(3)])
    assert np.allclose(np.asarray(frames["theta_hat"]), each.mean(0), atol=1e-6)
    assert np.allclose(np.asarray(frames["theta_hat_std"]), each.std(0), atol=1e-6)
    assert pred.info["ensemble"] == 3 and np.isclose(pred.info["theta_hat_std_mean"]["B_omega"], each.std(0).mean(), atol=1e-6)


def test_a_single_models_predictions_have_no_spread_column(store: Path) -> None:
    single, _ = models(store)
    out = run_json("predict", "--model", single.id, "--store", str(store))
    table = pq.read_table(Path(out["artifact"]["path"]) / "predictions.parquet")
    assert "theta_hat_std" not in table.column_names and "theta_hat" in table.column_names


def test_teach_draws_one_member_per_episode_from_the_episodes_streams() -> None:
    task = TASKS["lunar-lander"]().replace(steps=5)
    ens = ModelEnsemble([member(task, s) for s in range(3)])
    N = 24
    runs = []
    for _ in range(2):
        mdp = TeachingMDP(task, human_model("fitted", task, f_phi=ens, members=True), 0.5, Draws.per_row(range(7, 7 + N)))
        mdp.reset()
        assigned, thetas, steps = [mdp.s.member.clone()], [mdp.theta.clone()], []
        g = torch.Generator().manual_seed(3)
        for t in range(task.steps):
            state, u_h = mdp.state, mdp.u_h
            result = mdp.step(torch.rand(N, 1, generator=g, dtype=torch.float64) * 2 - 1)
            if t < task.steps - 1:
                steps.append(ens.features(state.x, u_h, mdp.state.x, state.goal))
                thetas.append(mdp.theta.clone())
        assigned.append(mdp.s.member.clone())  # the episodes begun at the reset draw again
        runs.append((assigned, torch.stack(thetas, 1), torch.stack(steps, 1), result))
    (a1, th1, st1, _), (a2, th2, _, _) = runs
    assert torch.equal(a1[0], a2[0]) and torch.equal(th1, th2)  # the same seeds draw the same members
    assert set(a1[0].tolist()) == {0, 1, 2} and not torch.equal(a1[0], a1[1])
    with torch.no_grad():  # each episode's theta follows its own member alone, fed the episode's steps
        for i in range(N):
            own = ens.member(int(a1[0][i]))(st1[i : i + 1])[0, : th1.shape[1]]
            assert torch.allclose(th1[i], own, atol=1e-5)
    # env i's member comes from env i's own stream: a batch of other size draws the same for the rows it shares
    few = TeachingVecEnv(task, human_model("fitted", task, f_phi=ens, members=True), 0.5, 5, seed=7)
    few.reset()
    assert torch.equal(few.mdp.s.member, a1[0][:5])


def test_init_from_an_ensemble_needs_the_same_number_of_members(store: Path, tmp_path: Path) -> None:
    _, ens_art = models(store)
    copy = tmp_path / "s"
    shutil.copytree(store, copy)
    result = invoke("fit", "--epochs", "1", "--init-from", ens_art.id, "--ensemble", "2", "--store", str(copy))
    assert result.exit_code == 2 and "the model is an ensemble of 3 members, fit.ensemble is 2; fix: --set fit.ensemble=3" in result.stderr
    result = invoke("fit", "--epochs", "1", "--init-from", ens_art.id, "--store", str(copy))
    assert result.exit_code == 2 and "fix: --set fit.ensemble=3" in result.stderr
    out = run_json("fit", "--epochs", "1", "--init-from", ens_art.id, "--ensemble", "3", "--store", str(copy))
    assert out["ensemble"] == 3
    bad = invoke("fit", "--ensemble", "0", "--store", str(copy))
    assert bad.exit_code == 2 and "fit.ensemble must be in [1, 64] members, got 0" in bad.stderr
