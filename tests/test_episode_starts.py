"""f_phi as a gradient learner of fitted step (fit.arch = gradient-step) and a fit whose episodes each have a start (fit.start = episode)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import invoke, run_json
from test_gradient_rule import demo_rollout, steps_of

from midle_cli.artifacts import model_io
from midle_cli.learners import learner_config
from midle_cli.model import ModelConfig, TrainConfig, build_model, score, train
from midle_cli.model.forms.bayes_step import BayesStepForm
from midle_cli.model.forms.gradient import GradientStepForm
from midle_cli.model.train import EpisodeStarts, _fit_validation_starts
from midle_cli.stages.common import torch_threads
from midle_cli.tasks import TASKS, Task, TaskState

PHYSICAL = ["lunar-lander", "robot-arm"]


def step_model(task: Task, seed: int = 0) -> GradientStepForm:
    layout = task.layout
    torch.manual_seed(seed)
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="gradient-step"),
                        task)
    assert isinstance(model, GradientStepForm)
    return model


def as_learner(model: GradientStepForm, task: Task, theta0: torch.Tensor) -> None:
    """Give the model the task learner's step (eta * step_scale, in G's units) and the start theta0 (d,)."""
    cfg = learner_config(task, None)
    scale = torch.tensor(cfg.step_scale or (1.0,) * task.layout.dim)
    low, high = torch.tensor(task.layout.low), torch.tensor(task.layout.high)
    with torch.no_grad():
        model.gain.copy_(cfg.eta * scale * model.grad_std / (high - low))
        model.head[-1].weight.zero_()
        model.head[-1].bias.copy_(torch.logit((theta0.float() - low) / (high - low)))


@pytest.mark.parametrize("name", PHYSICAL)
def test_with_the_learners_step_the_gradient_step_form_is_the_prediction_error_learner(name: str) -> None:
    task = TASKS[name]().replace(demo_theta0_spread=0.0)
    traj, seq = demo_rollout(task, 3, 12)
    model = step_model(task)
    model.set_feature_scale(seq)
    as_learner(model, task, traj.theta[0, 0])
    theta = model(steps_of(model, seq))
    assert torch.allclose(theta[:, :-1], traj.theta, atol=2e-4)
    assert (traj.theta[:, -1] - traj.theta[:, 0]).abs().max() > 0.05  # theta moved


def test_a_start_offset_moves_each_episode_from_its_own_theta0() -> None:
    """With the learner's step, offsets that put each episode's start at its true theta_0 reproduce episodes of different starts."""
    task = TASKS["robot-arm"]()  # demos jitter theta_0
    traj, seq = demo_rollout(task, 4, 10)
    assert (traj.theta[:, 0] - traj.theta[0, 0]).abs().max() > 0.05  # the starts differ
    model = step_model(task)
    model.set_feature_scale(seq)
    as_learner(model, task, torch.tensor(task.theta_0, dtype=torch.float64))
    low, high = model.low.double(), model.high.double()
    offset = (torch.logit((traj.theta[:, 0] - low) / (high - low)) - model.start_z().double()).float()
    theta, _ = model.with_scale(steps_of(model, seq), offset)
    assert torch.allclose(theta[:, :-1], traj.theta, atol=2e-4)
    shared = model(steps_of(model, seq))
    assert (shared[:, :-1] - traj.theta).abs().max() > 0.05  # without the offsets the episodes are not reproduced


def test_the_transformer_refuses_a_start_offset() -> None:
    task = TASKS["lunar-lander"]()
    layout = task.layout
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex))
    with pytest.raises(ValueError, match="recurrent"):
        model.with_scale(torch.zeros(2, 3, model.cfg.step_features), torch.zeros(2, 1))


def test_training_starts_are_centred_on_the_shared_start() -> None:
    starts = EpisodeStarts(5, 2, centred=True)
    with torch.no_grad():
        starts.delta.copy_(torch.randn(5, 2))
    assert torch.allclose(starts.offsets().mean(0), torch.zeros(2), atol=1e-6)
    assert torch.equal(starts.offsets(torch.tensor([1, 3])), starts.offsets()[[1, 3]])
    free = EpisodeStarts(5, 2, centred=False)
    assert free.offsets() is free.delta


def test_fitting_the_validation_starts_leaves_f_phi_as_it_was() -> None:
    task = TASKS["lunar-lander"]()
    _, seq = demo_rollout(task, 4, 8)
    model = step_model(task)
    model.set_feature_scale(seq)
    with torch.no_grad():
        model.gain.fill_(0.05)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    starts = EpisodeStarts(4, model.cfg.outputs, centred=False)
    loss_before = -float(score(model, task, seq, starts.offsets().detach()).loglik.sum())
    opt = torch.optim.Adam([starts.delta], lr=0.05)
    for _ in range(5):
        _fit_validation_starts(model, task, seq, starts, opt)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert starts.delta.abs().max() > 0.01
    assert -float(score(model, task, seq, starts.offsets().detach()).loglik.sum()) < loss_before  # the starts fit the commands better


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_a_fit_with_a_start_per_episode_recovers_each_demos_theta0() -> None:
    """Lunar lander demos with theta_0 spread over [0.5, 1.5]: each training episode's fitted start follows its true one,
    and the model's step is the learner's; one shared start cannot follow them."""
    task = TASKS["lunar-lander"]()
    traj, seq = demo_rollout(task, 40, task.steps, seed=5)
    train_seq, val_seq = seq.select(torch.arange(32)), seq.select(torch.arange(32, 40))
    model = step_model(task)
    model.set_feature_scale(train_seq)
    with torch_threads(1):
        train(model, task, train_seq, val_seq, TrainConfig(epochs=40, patience=40, start="episode"))
    assert model.episode_starts is not None
    true0, fitted0 = train_seq.theta[:, 0, 0], model.episode_starts[:, 0].double()
    corr = torch.corrcoef(torch.stack([true0, fitted0]))[0, 1]
    assert corr > 0.9, f"correlation of fitted and true starts {float(corr):.3f}"
    assert abs(float(fitted0.mean() - true0.mean())) < 0.1
    cfg = learner_config(task, None)
    true_gain = cfg.eta * model.grad_std[0] / (model.high - model.low)[0]
    assert abs(float(model.gain[0] / true_gain) - 1.0) < 0.2, f"gain {float(model.gain[0]):.4f} against the learner's {float(true_gain):.4f}"


def test_a_shared_start_fit_records_no_episode_starts() -> None:
    task = TASKS["lunar-lander"]()
    _, seq = demo_rollout(task, 6, 6)
    model = step_model(task)
    model.set_feature_scale(seq)
    train(model, task, seq.select(torch.arange(4)), seq.select(torch.arange(4, 6)), TrainConfig(epochs=1))
    assert model.episode_starts is None


def test_fit_writes_the_starts_block_and_a_shared_start_keeps_its_id(store: Path) -> None:
    run_json("simulate", "--task", "lunar-lander", "--episodes", "10", "--store", str(store))
    shared = run_json("fit", "--epochs", "2", "--set", "fit.arch=gradient-step", "--store", str(store))
    same = run_json("fit", "--epochs", "2", "--set", "fit.arch=gradient-step", "--set", "fit.start=shared", "--store", str(store))
    assert same["artifact"]["id"] == shared["artifact"]["id"] and same["up_to_date"]
    own = run_json("fit", "--epochs", "5", "--set", "fit.arch=gradient-step", "--set", "fit.start=episode", "--store", str(store))
    assert own["artifact"]["id"] != shared["artifact"]["id"]
    meta = json.loads((Path(own["artifact"]["path"]) / "model.json").read_text())
    assert meta["train"]["start"] == "episode" and meta["start"]["form"] == "episode" and meta["start"]["episodes"] == 8
    assert set(meta["start"]["std"]) == {"B_omega"} and meta["start"]["std"]["B_omega"] > 0
    plain = json.loads((Path(shared["artifact"]["path"]) / "model.json").read_text())
    assert "start" not in plain and "start" not in plain["train"]  # a shared start writes the model.json of before


def test_a_start_per_episode_needs_two_training_episodes(store: Path) -> None:
    run_json("simulate", "--task", "lunar-lander", "--episodes", "2", "--store", str(store))
    result = invoke("fit", "--epochs", "1", "--set", "fit.arch=gradient-step", "--set", "fit.start=episode", "--store", str(store))
    assert result.exit_code == 3 and "fit.start=episode measures how far starts spread" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize(("settings", "message"), [
    (["fit.start=episode"], "fit.start=episode needs a recurrent f_phi"),
    (["fit.start=each"], "fit.start must be one of shared, episode"),
])
def test_fit_refuses_a_start_it_cannot_fit(store: Path, settings: list[str], message: str) -> None:
    run_json("simulate", "--task", "lunar-lander", "--episodes", "4", "--store", str(store))
    result = invoke("fit", "--epochs", "1", *[a for s in settings for a in ("--set", s)], "--store", str(store))
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output


def bayes_model(task: Task, seed: int = 0) -> BayesStepForm:
    layout = task.layout
    torch.manual_seed(seed)
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="bayes-step"), task)
    assert isinstance(model, BayesStepForm)
    return model


def test_with_the_learners_temperature_and_prior_the_bayes_step_form_is_the_bayesian_learner() -> None:
    task = TASKS["goal-influence"]().replace(demo_theta0_spread=0.0)
    traj, seq = demo_rollout(task, 3, 12)
    model = bayes_model(task)
    model.set_feature_scale(seq)
    with torch.no_grad():
        model.gain.fill_(learner_config(task, None).eta)
        model.head[-1].weight.zero_()
        model.head[-1].bias.copy_(task.prior_log_posterior(traj.theta[:1, 0])[0].float())
    theta = model(steps_of(model, seq))
    assert torch.allclose(theta[:, :-1], traj.theta, atol=1e-5)
    assert (traj.theta[:, -1] - traj.theta[:, 0]).abs().max() > 0.05  # the belief moved


def test_the_evidence_in_the_goals_frame_is_the_learners_own() -> None:
    """The executed command read back from x' and the state from the goal's frame give the Bayesian learner's likelihoods."""
    task = TASKS["goal-influence"]()
    traj, _ = demo_rollout(task, 4, 3, seed=1)
    for t in range(3):
        state = TaskState(traj.x[:, t], traj.phase[:, t], traj.goal[:, t])
        expected = task.theta_set_log_likelihood(state, traj.u[:, t])
        got = task.goal_relative_evidence(traj.x[:, t] - traj.goal[:, t], traj.x_next[:, t] - traj.goal[:, t])
        assert torch.allclose(got, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("task", "settings", "message"), [
    ("lunar-lander", ["fit.arch=bayes-step"], "fit.arch=bayes-step: task lunar-lander's human is not a Bayesian learner"),
    ("goal-influence", ["fit.arch=bayes-step", "fit.confidence=true"], "fit.arch=bayes-step reads the human's rationality"),
])
def test_fit_refuses_the_bayes_step_form_where_it_does_not_apply(store: Path, task: str, settings: list[str], message: str) -> None:
    run_json("simulate", "--task", task, "--episodes", "4", "--store", str(store))
    result = invoke("fit", "--epochs", "1", *[a for s in settings for a in ("--set", s)], "--store", str(store))
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output
    assert not (store / "model").exists() or not any((store / "model").iterdir())


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_a_bayes_step_model_reads_back_from_its_artifact(store: Path) -> None:
    run_json("simulate", "--task", "goal-influence", "--episodes", "10", "--store", str(store))
    out = run_json("fit", "--epochs", "10", "--set", "fit.arch=bayes-step", "--set", "fit.start=episode", "--store", str(store))
    assert out["best_epoch"] > 0
    model, meta = model_io.read(Path(out["artifact"]["path"]))
    assert isinstance(model, BayesStepForm) and float(model.gain[0]) != 0.0 and meta["start"]["form"] == "episode"
