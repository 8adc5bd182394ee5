"""f_phi in its gradient form: the prediction-error gradient it reads, the learner it contains, its graph, storage and a fit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from conftest import invoke, run_json

from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts import model_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.learners import Learner, learner_config
from midle_cli.model import ModelConfig, Sequences, TrainConfig, build_model, score, train
from midle_cli.model.forms.gradient import GradientForm, check_goal_frame
from midle_cli.rollout import RandomCorrection, Trajectory, rollout
from midle_cli.stages.common import to_sequences, torch_threads
from midle_cli.tasks import TASKS, Task, TaskState
from midle_cli.tasks.goal_influence import GoalInfluence

PHYSICAL = ["lunar-lander", "robot-arm"]


def gradient_for(task: Task, seed: int = 0, **sizes) -> GradientForm:
    layout = task.layout
    torch.manual_seed(seed)
    cfg = ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="gradient", **sizes)
    model = build_model(cfg, task)
    assert isinstance(model, GradientForm)
    return model


def demo_rollout(task: Task, episodes: int, steps: int, seed: int = 0) -> tuple[Trajectory, Sequences]:
    g = torch.Generator().manual_seed(seed)
    state, theta0 = task.initial(episodes, g, demo=True)
    learner = Learner(task, learner_config(task, None))
    traj = rollout(task, learner, RandomCorrection(task, task.assist_scale, g), state, theta0, steps, 0.5, g)
    seq = Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(episodes, steps, dtype=torch.bool), traj.theta)
    return traj, seq


def steps_of(model: GradientForm, seq: Sequences) -> torch.Tensor:
    return model.features(seq.x, seq.u_h, seq.x_next, seq.goal)


def scaled_on_demos(task: Task, episodes: int, steps: int) -> tuple[Trajectory, Sequences, GradientForm]:
    """Demos of the task's learner and a fresh gradient-form f_phi standardised on them."""
    traj, seq = demo_rollout(task, episodes, steps)
    model = gradient_for(task)
    model.set_feature_scale(seq)
    return traj, seq, model


@pytest.mark.parametrize("name", PHYSICAL)
def test_an_untrained_gradient_form_holds_theta_at_theta0(name: str) -> None:
    task = TASKS[name]()
    _, seq, model = scaled_on_demos(task, 3, 8)
    theta = model(steps_of(model, seq))
    assert torch.allclose(theta, theta[:, :1].expand_as(theta), atol=1e-6)


@pytest.mark.parametrize("name", PHYSICAL)
def test_the_gradient_it_reads_is_the_prediction_error_learners_step(name: str) -> None:
    """G_t times its stored spread is -grad ||x^' - x'||^2, the step of a prediction-error learner with eta 1, from the learner's own code."""
    task = TASKS[name]()
    _, seq, model = scaled_on_demos(task, 4, 6)
    g = torch.Generator().manual_seed(3)
    low, high = torch.tensor(task.layout.low, dtype=torch.float64), torch.tensor(task.layout.high, dtype=torch.float64)
    plain = Learner(task, learner_config(task, None, {"eta": 1.0, "step_scale": ()}))
    for t in range(seq.x.shape[1]):
        theta = low + (high - low) * torch.rand(4, task.layout.dim, generator=g, dtype=torch.float64)
        state = TaskState(seq.x[:, t], torch.zeros(4, dtype=torch.long), seq.goal[:, t])
        expected = plain.gradient_step("prediction-error", theta, state, seq.u_h[:, t], seq.u_h[:, t], seq.x_next[:, t])
        got = model.prediction_gradient(theta, steps_of(model, seq)[:, t]) * model.grad_std.double()
        assert torch.allclose(got, expected, rtol=1e-4, atol=1e-6)


def test_the_stored_spread_is_the_gradients_std_at_mid_range_theta() -> None:
    task = TASKS["robot-arm"]()
    _, seq, model = scaled_on_demos(task, 5, 10)
    mid = torch.tensor([(lo + hi) / 2 for lo, hi in zip(task.layout.low, task.layout.high)], dtype=torch.float64)
    learner = Learner(task, learner_config(task, None, {"eta": 1.0, "step_scale": ()}))
    rows = [learner.gradient_step("prediction-error", mid.expand(5, -1), TaskState(seq.x[:, t], torch.zeros(5, dtype=torch.long),
            seq.goal[:, t]), seq.u_h[:, t], seq.u_h[:, t], seq.x_next[:, t]) for t in range(10)]
    assert torch.allclose(model.grad_std.double(), torch.cat(rows).std(0), rtol=1e-4)


@pytest.mark.parametrize("name", PHYSICAL)
def test_with_the_learners_gain_and_theta0_the_gradient_form_is_the_prediction_error_learner(name: str) -> None:
    """MLP at 0, gain = eta * step_scale in G's units, theta^_0 = theta_0: f_phi reproduces the simulated learner's theta_t."""
    task = TASKS[name]().replace(demo_theta0_spread=0.0)  # one theta_0, which the start token can hold
    traj, seq, model = scaled_on_demos(task, 3, 12)
    cfg = learner_config(task, None)
    scale = torch.tensor(cfg.step_scale or (1.0,) * task.layout.dim)
    low, high = torch.tensor(task.layout.low), torch.tensor(task.layout.high)
    with torch.no_grad():
        model.gain.copy_(cfg.eta * scale * model.grad_std / (high - low))
        head = model.head[-1]
        head.weight.zero_()
        head.bias.copy_(torch.logit((traj.theta[0, 0].float() - low) / (high - low)))
    theta = model(steps_of(model, seq))
    assert torch.allclose(theta[:, :-1], traj.theta, atol=2e-4)
    assert (traj.theta[:, -1] - traj.theta[:, 0]).abs().max() > 0.05  # theta did move: the check is not of a constant


def test_a_planner_differentiates_through_the_gradient_it_reads() -> None:
    """d theta^_T / d x_{t+1} along the gradient path equals central finite differences (the MLP at 0)."""
    task = TASKS["robot-arm"]()
    _, seq, model = scaled_on_demos(task, 2, 5)
    with torch.no_grad():
        model.gain.fill_(0.5)
    steps = steps_of(model, seq).double()
    n, m = task.n, task.m
    index = (0, 2, n + m)  # episode 0, step 2, first entry of x_{t+1}

    def last_theta(s: torch.Tensor) -> torch.Tensor:
        return model(s.float())[0, -1, 0].double()

    s = steps.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(last_theta(s), s)
    eps = 1e-2
    up, down = steps.clone(), steps.clone()
    up[index] += eps
    down[index] -= eps
    with torch.no_grad():
        numeric = float((last_theta(up) - last_theta(down)) / (2 * eps))
    assert abs(numeric) > 1e-3
    assert float(auto[index]) == pytest.approx(numeric, rel=2e-2)


def _global_gradient(theta: torch.Tensor, raw: torch.Tensor, error) -> torch.Tensor:
    """The plain reference: the gradient differentiated on the whole graph theta carries (quadratic in the episode's length)."""
    wrt = torch.zeros_like(theta, requires_grad=True)
    (grad,) = torch.autograd.grad(error(theta + wrt, raw), wrt, create_graph=True)
    return grad


@pytest.mark.parametrize("arch", ["gradient", "gradient-step"])
def test_the_step_local_second_derivatives_equal_the_whole_graphs(arch: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A loss over a 12-step episode: its gradients in every weight and in the steps, and a second derivative of it, are the
    same whether G_t's derivatives are taken on the step's own leaves or on the whole episode's graph."""
    from midle_cli.model.forms import gradient as form_module

    task = TASKS["robot-arm"]()
    traj, seq = demo_rollout(task, 3, 12)
    torch.manual_seed(1)
    model = build_model(ModelConfig(task.n, task.m, task.layout.low, task.layout.high, task.layout.simplex, arch=arch), task)
    model.set_feature_scale(seq)
    with torch.no_grad():
        model.gain.fill_(0.3)
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))  # weights away from their zero start, so every path carries a derivative

    def derivatives() -> list[torch.Tensor]:
        steps = steps_of(model, seq).detach().requires_grad_(True)
        loss = (model(steps)[:, 1:] - traj.theta.float()).square().sum()
        weights = [p for p in model.parameters() if p.requires_grad]
        first = torch.autograd.grad(loss, [*weights, steps], create_graph=True)
        (second,) = torch.autograd.grad(first[-1].square().sum(), model.gain)
        return [g.detach() for g in first] + [second]

    local = derivatives()
    monkeypatch.setattr(form_module.LocalGradient, "apply", _global_gradient)
    reference = derivatives()
    for a, b in zip(local, reference):
        assert torch.allclose(a.double(), b.double(), rtol=1e-6, atol=1e-9)
    assert local[-1].abs().max() > 0  # the second derivative is not zero by construction


def test_storage_round_trip_rebuilds_the_prediction_from_the_recorded_task(tmp_path: Path) -> None:
    """A lander with another A: the model read back follows the recorded task's prediction, not the default task's."""
    task = TASKS["lunar-lander"]().replace(A=((1.0, 0.2), (0.0, 0.8)))
    _, seq, model = scaled_on_demos(task, 3, 6)
    with torch.no_grad():
        model.gain.fill_(0.05)
        model.rule[-1].bias.fill_(0.01)
    model_io.write(tmp_path, model, {"task": TaskRecord.of(task).to_json()}, [], {"episode_index": [0]})
    again, _ = model_io.read(tmp_path)
    steps = steps_of(model, seq)
    assert isinstance(again, GradientForm) and torch.equal(again(steps), model(steps))
    default = gradient_for(TASKS["lunar-lander"]())
    default.load_state_dict(model.state_dict())
    assert not torch.allclose(default(steps), model(steps))  # the recorded A matters: the check above can fail
    meta = json.loads((tmp_path / model_io.META).read_text())
    meta["task"]["bogus"] = 1
    (tmp_path / model_io.META).write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="cannot load the model .*UsageError"):  # a recorded task that no longer builds
        model_io.read(tmp_path)
    del meta["task"]
    (tmp_path / model_io.META).write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="cannot load the model .*KeyError"):
        model_io.read(tmp_path)


def test_a_fine_tune_follows_the_new_demos_task(tmp_path: Path) -> None:
    """--init-from a gradient model on demos with other task constants: the stored scores are those of the model read back."""
    store = tmp_path / "store"
    run_json("simulate", "--episodes", "6", "--steps", "6", "--store", str(store))
    parent = run_json("fit", "--epochs", "2", "--set", "fit.arch=gradient", "--set", "fit.response_episodes=0", "--store", str(store))
    other = run_json("simulate", "--episodes", "6", "--steps", "6", "--set", "task.A=[[1.0,0.2],[0.0,0.8]]", "--store", str(store))
    child = run_json("fit", "--epochs", "1", "--init-from", parent["artifact"]["id"], "--demos", other["artifact"]["id"],
                     "--set", "fit.arch=gradient", "--set", "fit.response_episodes=0", "--store", str(store))
    folder = Path(child["artifact"]["path"])
    model, meta = model_io.read(folder)
    data = demos_io.read(Path(other["artifact"]["path"]))
    task = TaskRecord.from_json(meta["task"], "model.json").build()
    seq = to_sequences(data, list(range(len(data.episodes["episode_index"]))), task, "demos")
    val = seq.select(torch.tensor([data.episodes["episode_index"].index(e) for e in meta["episodes"]["validation"]]))
    with torch.no_grad():
        s = score(model, task, val)
    stored = model_io.read_validation(folder)["loglik_per_step"]
    assert (s.loglik.sum(1) / val.mask.sum(1)).tolist() == pytest.approx(stored, rel=1e-6)


def test_the_gradient_form_needs_a_task_prediction_and_box_bounds() -> None:
    task = TASKS["robot-arm"]()
    cfg = ModelConfig(task.n, task.m, task.layout.low, task.layout.high, arch="gradient")
    with pytest.raises(ValueError, match="the gradient form of f_phi reads the task's constants; none was given"):
        build_model(cfg)
    belief = GoalInfluence()
    with pytest.raises(ValueError, match="box bounds"):
        build_model(ModelConfig(belief.n, belief.m, belief.layout.low, belief.layout.high, True, arch="gradient"),
                    belief)


def test_fit_refuses_the_gradient_form_where_theta_is_not_in_the_prediction_or_the_goal_matters() -> None:
    belief = GoalInfluence()
    _, seq = demo_rollout(belief, 2, 4)
    with pytest.raises(UsageError, match="theta does not enter the human's prediction.*fix: --set fit.arch=rule"):
        check_goal_frame(belief, seq, "demos d", "gradient")
    arm = TASKS["robot-arm"]()
    _, seq = demo_rollout(arm, 2, 4)
    check_goal_frame(arm, seq, "demos d", "gradient")  # the arm's dynamics do not depend on where the goal is
    lander = TASKS["lunar-lander"]()
    _, seq = demo_rollout(lander, 2, 4)
    check_goal_frame(lander, seq, "demos d", "gradient")  # the lander's goal is the origin
    moved = seq._replace(goal=seq.goal + 1.0, x=seq.x + 1.0, x_next=seq.x_next + 1.0)
    with pytest.raises(UsageError, match="depends on where the goal is"):
        check_goal_frame(lander, moved, "demos d", "gradient")


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_fitting_the_gradient_form_tracks_theta_on_a_reduced_problem() -> None:
    task = TASKS["robot-arm"]().replace(steps=30, demo_theta0_spread=0.0)
    _, seq = demo_rollout(task, 40, 30)
    train_seq, val_seq = seq.select(torch.arange(32)), seq.select(torch.arange(32, 40))
    model = gradient_for(task, encoder_hidden=32)
    model.set_feature_scale(train_seq)
    with torch_threads(1):
        _, curve, best = train(model, task, train_seq, val_seq, TrainConfig(epochs=25, patience=25))
    assert curve[best].val_loglik > curve[0].val_loglik + 1.0
    assert curve[best].theta_error <= 0.5 * curve[0].theta_error
    assert math.isfinite(curve[best].theta_error)


def test_the_cli_fits_the_gradient_form_and_refuses_it_on_goal_influence(tmp_path: Path) -> None:
    store = tmp_path / "store"
    run_json("simulate", "--task", "robot-arm", "--episodes", "6", "--steps", "8", "--store", str(store))
    out = run_json("fit", "--epochs", "2", "--set", "fit.arch=gradient", "--set", "fit.response_episodes=4", "--store", str(store))
    model, _ = model_io.read(Path(out["artifact"]["path"]))
    assert isinstance(model, GradientForm)
    bad = invoke("fit", "--epochs", "1", "--init-from", out["artifact"]["id"], "--set", "fit.arch=rule", "--store", str(store))
    assert bad.exit_code == 2 and "the model's form is gradient, fit.arch is rule; fix: --set fit.arch=gradient" in bad.stderr
    goal = tmp_path / "goal"
    run_json("simulate", "--task", "goal-influence", "--episodes", "4", "--steps", "6", "--store", str(goal))
    refused = invoke("fit", "--epochs", "1", "--set", "fit.arch=gradient", "--store", str(goal))
    assert refused.exit_code == 2 and len(refused.stderr.strip().splitlines()) == 1 and "Traceback" not in refused.stderr
    assert "fix: --set fit.arch=rule" in refused.stderr and not (goal / "model").exists()
