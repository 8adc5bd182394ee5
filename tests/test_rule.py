"""f_phi as a learned update rule: causality, bounds, its closed form, online tracking, storage, and a fit."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from model_steps import online_thetas, random_steps

from midle_cli.artifacts import model_io
from midle_cli.errors import ArtifactError
from midle_cli.learners import Learner, learner_config
from midle_cli.model import ModelConfig, ModelEnsemble, Sequences, TrainConfig, build_model, train
from midle_cli.model.forms.rule import RuleForm
from midle_cli.model.forms.transformer import TransformerForm
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.stages.common import torch_threads
from midle_cli.tasks import TASKS
from midle_cli.tasks.goal_influence import GoalInfluence

f64 = torch.float64


def rule_for(task, seed: int = 0, **sizes) -> RuleForm:
    layout = task.layout
    torch.manual_seed(seed)
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="rule", **sizes))
    assert isinstance(model, RuleForm)
    return model


def with_random_rule(model: RuleForm, seed: int = 1) -> RuleForm:
    """The rule's last layer starts at zero (theta held); give it weights so that theta moves."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.rule[-1].parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    return model.eval()


def test_an_untrained_rule_holds_theta_at_theta0() -> None:
    model = rule_for(TASKS["robot-arm"]())
    theta = model(random_steps(3, 9, model.cfg.step_features))
    assert torch.equal(theta, theta[:, :1].expand_as(theta))


def test_a_constant_rule_moves_theta_along_the_bounds_map_in_closed_form() -> None:
    task = TASKS["lunar-lander"]()
    model = rule_for(task)
    with torch.no_grad():
        model.rule[-1].bias.fill_(0.25)  # g = 0.25 whatever the step: z_t = z_0 + 0.25 t
    theta = model(random_steps(2, 6, model.cfg.step_features))
    z0 = float(model.head(model.ln_out(model.start))[0].detach())
    low, high = task.layout.low[0], task.layout.high[0]
    expected = [low + (high - low) / (1.0 + math.exp(-(z0 + 0.25 * t))) for t in range(7)]
    assert theta[0, :, 0].tolist() == pytest.approx(expected, abs=1e-6)
    assert torch.equal(theta[0], theta[1])


def test_bounds_and_the_simplex_hold_for_every_task() -> None:
    for cls in TASKS.values():
        task = cls()
        model = with_random_rule(rule_for(task))
        theta = model(5.0 * random_steps(3, 7, model.cfg.step_features))
        low, high = torch.tensor(task.layout.low, dtype=f64), torch.tensor(task.layout.high, dtype=f64)
        assert theta.shape == (3, 8, task.layout.dim) and theta.dtype == f64
        assert (theta >= low).all() and (theta <= high).all()
    simplex = with_random_rule(rule_for(GoalInfluence()))
    beliefs = simplex(10.0 * random_steps(4, 6, simplex.cfg.step_features))
    assert (beliefs >= 0).all() and (beliefs.sum(-1) <= 1 + 1e-9).all()


def test_a_future_step_never_changes_an_earlier_theta() -> None:
    model = with_random_rule(rule_for(TASKS["robot-arm"]()))
    s = random_steps(2, 10, model.cfg.step_features)
    changed = s.clone()
    changed[:, 6] += 3.0  # step 6 may only influence theta_7 and later
    base, after = model(s), model(changed)
    assert torch.equal(after[:, :7], base[:, :7])
    assert not torch.allclose(after[:, 7], base[:, 7])


@pytest.mark.parametrize("members", [1, 3])
def test_online_tracking_equals_the_whole_sequence(members: int) -> None:
    task = TASKS["robot-arm"]()
    parts = [with_random_rule(rule_for(task, seed=k), seed=k + 1) for k in range(members)]
    model = parts[0] if members == 1 else ModelEnsemble(parts).eval()
    s = random_steps(3, 12, parts[0].cfg.step_features)
    whole = model(s)
    assert torch.allclose(online_thetas(model, s), whole, atol=1e-6)


def test_storage_round_trip_keeps_the_rule_and_old_models_read_as_transformers(tmp_path) -> None:
    task = TASKS["robot-arm"]()
    model = with_random_rule(rule_for(task))
    model_io.write(tmp_path, model, {}, [], {"episode_index": [0]})
    again, _ = model_io.read(tmp_path)
    s = random_steps(2, 5, model.cfg.step_features)
    assert isinstance(again, RuleForm) and torch.equal(again(s), model(s))
    meta = json.loads((tmp_path / model_io.META).read_text())
    del meta["model_config"]["arch"]
    (tmp_path / model_io.META).write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="cannot load the model .*RuntimeError"):  # rule weights do not fit a transformer
        model_io.read(tmp_path)
    legacy = TransformerForm(dataclasses.replace(model.cfg, arch="transformer"))
    model_io.write(tmp_path, legacy, {}, [], {"episode_index": [0]})
    meta = json.loads((tmp_path / model_io.META).read_text())
    del meta["model_config"]["arch"]
    (tmp_path / model_io.META).write_text(json.dumps(meta))
    read_back, _ = model_io.read(tmp_path)
    assert type(read_back) is TransformerForm


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_fitting_the_rule_raises_likelihood_and_tracks_theta_on_a_reduced_problem() -> None:
    task = TASKS["robot-arm"]().replace(steps=30, demo_theta0_spread=0.0)  # one prior, as in the paper
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(40, g, demo=True)
    traj = rollout(task, Learner(task, learner_config(task, None)), RandomCorrection(task, task.assist_scale, g), state, theta0, 30, 0.5, g)
    seq = Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(40, 30, dtype=torch.bool), traj.theta)
    train_seq, val_seq = seq.select(torch.arange(32)), seq.select(torch.arange(32, 40))
    model = rule_for(task, encoder_hidden=32)
    model.set_feature_scale(train_seq)
    with torch_threads(1):  # a small sequential loop: more threads only contend
        _, curve, best = train(model, task, train_seq, val_seq, TrainConfig(epochs=25, patience=25))
    assert curve[best].val_loglik > curve[0].val_loglik + 1.0
    assert curve[best].theta_error <= 0.5 * curve[0].theta_error
