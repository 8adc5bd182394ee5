"""The forms registry's contract, checked on every form: what each record says holds for the model it builds.

For every form in FORMS: whole-sequence scoring equals online tracking; an untrained recurrent form
holds theta_0; bounds hold; a model survives the store's round trip; a form that reads the task
follows the task it is given; and a new form is one module and one record (a toy form here).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import run_json
from model_steps import online_thetas

from midle_cli.artifacts import model_io
from midle_cli.learners import FAMILIES, Learner, learner_config
from midle_cli.model import FORMS, Form, ModelConfig, RecurrentForm, Sequences, build_model, form_of
from midle_cli.model.forms.rule import RuleForm
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import TASKS, Task

FORM_TASK = {"transformer": "robot-arm", "rule": "robot-arm", "gradient": "lunar-lander", "gradient-step": "lunar-lander",
             "bayes-step": "goal-influence", "adaptive": "lunar-lander"}
"""A task each form applies to (the gradient forms need theta in the prediction, bayes-step a finite theta set)."""


def demos(task: Task, episodes: int = 4, steps: int = 7, seed: int = 0) -> Sequences:
    g = torch.Generator().manual_seed(seed)
    state, theta0 = task.initial(episodes, g, demo=True)
    traj = rollout(task, Learner(task, learner_config(task, None)), RandomCorrection(task, task.assist_scale, g), state, theta0,
                   steps, 0.5, g)
    return Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(episodes, steps, dtype=torch.bool), traj.theta)


def model_of(name: str, seed: int = 0, moved: bool = True) -> tuple[Task, torch.nn.Module, Sequences]:
    """A small model of form ``name`` on its task, standardised on demos; ``moved``: every weight nudged off its start."""
    task = TASKS[FORM_TASK[name]]().replace(steps=7)
    layout = task.layout
    torch.manual_seed(seed)
    cfg = ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, d_model=16, n_heads=2, n_layers=1, d_ff=16,
                      encoder_hidden=16, arch=name)
    model = build_model(cfg, task)
    seq = demos(task)
    model.set_feature_scale(seq)
    if moved:
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=g))
    return task, model.eval(), seq


def test_every_form_has_a_task_of_its_own_here() -> None:
    assert set(FORM_TASK) == set(FORMS)


@pytest.mark.parametrize("name", list(FORMS))
def test_a_form_tracks_online_as_it_reads_a_whole_sequence(name: str) -> None:
    _, model, seq = model_of(name)
    with torch.no_grad():
        steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
        whole = model(steps)
        assert torch.allclose(online_thetas(model, steps), whole, atol=1e-5)
        # the planner's sampled candidates: a state repeated k times advances as k copies of itself
        theta, state = model.begin(seq.episodes)
        _, once = model.advance(state, steps[:, 0])
        theta_k, _ = model.advance(model.repeat_state(state, 3), steps[:, 0].repeat_interleave(3, 0))
    assert torch.allclose(theta_k, whole[:, 1].repeat_interleave(3, 0), atol=1e-5)


@pytest.mark.parametrize("name", [n for n, f in FORMS.items() if f.recurrent and f.starts_still])
def test_an_untrained_recurrent_form_holds_theta_0(name: str) -> None:
    _, model, seq = model_of(name, moved=False)
    with torch.no_grad():
        thetas = model(model.features(seq.x, seq.u_h, seq.x_next, seq.goal))
    assert torch.allclose(thetas, thetas[:, :1].expand_as(thetas), atol=1e-4)


@pytest.mark.parametrize("name", [n for n, f in FORMS.items() if not f.starts_still])
def test_an_untrained_form_that_starts_moving_steps_down_the_prediction_error(name: str) -> None:
    _, model, seq = model_of(name, moved=False)
    with torch.no_grad():
        steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
        theta_0, state = model.begin(seq.episodes)
        theta_1, _ = model.advance(state, steps[:, 0])
        G = model.prediction_gradient(theta_0, steps[:, 0])  # (B, d): minus the error's gradient, in the steps' spread
    moved = theta_1 - theta_0
    assert float(moved.abs().max()) > 1e-4
    assert bool(((moved * G).sum(-1) > 0).all())  # every episode's step runs down its own prediction error


@pytest.mark.parametrize("name", list(FORMS))
def test_a_form_keeps_theta_inside_the_tasks_bounds(name: str) -> None:
    task, model, seq = model_of(name)
    with torch.no_grad():
        theta = model(10.0 * model.features(seq.x, seq.u_h, seq.x_next, seq.goal))  # steps far outside the training spread
    low, high = torch.tensor(task.layout.low, dtype=torch.float64), torch.tensor(task.layout.high, dtype=torch.float64)
    assert bool(((theta >= low - 1e-9) & (theta <= high + 1e-9)).all())
    if task.layout.simplex:
        assert bool((theta.sum(-1) <= 1.0 + 1e-6).all())  # a float32 softmax


@pytest.mark.parametrize("name", list(FORMS))
def test_a_model_of_every_form_reads_back_from_its_files(name: str, tmp_path: Path) -> None:
    task, model, seq = model_of(name)
    meta = {"task": {"name": task.name, **dataclasses.asdict(task)}}
    model_io.write(tmp_path, model, meta, [], {"episode_index": []})
    again, _ = model_io.read(tmp_path)
    steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
    with torch.no_grad():
        assert torch.equal(again(steps), model(steps))
    assert type(again) is type(model)


@pytest.mark.parametrize("name", [n for n, f in FORMS.items() if f.reads_task])
def test_a_form_that_reads_the_task_follows_the_task_it_is_given(name: str) -> None:
    task, model, seq = model_of(name)
    other = task.replace(beta=task.beta * 3.0) if task.layout.simplex else task.replace(**_moved_dynamics(task))
    steps = model.features(seq.x, seq.u_h, seq.x_next, seq.goal)
    with torch.no_grad():
        before = model(steps)
        model.use_task(other)
        after = model(steps)
        model.use_task(task)
        back = model(steps)
    assert not torch.allclose(before, after, atol=1e-6)
    assert torch.equal(before, back)


def _moved_dynamics(task: Task) -> dict[str, object]:
    """The lander's known dynamics A moved, so the human's prediction, and a gradient form's G_t, change."""
    return {"A": ((1.0, 0.3), (0.0, 0.9))}


def test_each_form_names_learner_families_it_holds_and_answers_for_every_family() -> None:
    """The relation the claims tables read (Form.holds); each "yes" is shown exactly by an identity test (test_episode_starts,
    test_gradient_rule), each "in a limit" below."""
    for form in FORMS.values():
        assert set(form.contains) <= set(FAMILIES) and set(form.approaches) <= set(FAMILIES) - set(form.contains), form.name
        assert {form.holds(f) for f in FAMILIES} <= {"yes", "in a limit", "general" if form.general else "no"}, form.name
    assert FORMS["gradient-step"].holds("prediction-error") == "yes" and FORMS["gradient-step"].holds("threshold") == "no"
    assert FORMS["bayes-step"].holds("bayes") == "yes" and FORMS["bayes-step"].holds("likelihood") == "no"
    assert FORMS["transformer"].holds("prediction-error") == "general" and FORMS["adaptive"].holds("kalman") == "general"


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))


@pytest.mark.parametrize("family, saturation", [("prediction-error", 1e6), ("forgetting", 1e6), ("sign", 1e-7)])
def test_the_adaptive_form_at_the_limit_of_its_weights_is_the_learner(family: str, saturation: float) -> None:
    """s -> inf (a linear step) or s -> 0 (a sign step), the rate matching the learner's eta and lambda its forgetting."""
    task = TASKS["lunar-lander"]().replace(demo_theta0_spread=0.0, steps=12)
    config = learner_config(task, family)
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(3, g, demo=True)
    traj = rollout(task, Learner(task, config), RandomCorrection(task, task.assist_scale, g), state, theta0, 12, 0.5, g)
    seq = Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(3, 12, dtype=torch.bool), traj.theta)
    torch.manual_seed(0)
    model = build_model(ModelConfig(task.n, task.m, task.layout.low, task.layout.high, task.layout.simplex, arch="adaptive"), task)
    model.set_feature_scale(seq)
    low, high = torch.tensor(task.layout.low, dtype=torch.float64), torch.tensor(task.layout.high, dtype=torch.float64)
    step = config.eta * torch.tensor(config.step_scale or (1.0,) * task.layout.dim, dtype=torch.float64) / (high - low)
    if family != "sign":  # the step is in G's units (its stored spread); a sign step's size is eta whatever G's scale
        step = step * model.grad_std.double()
    with torch.no_grad():
        model.saturation.fill_(float(_inverse_softplus(torch.tensor(saturation, dtype=torch.float64))))
        s = torch.nn.functional.softplus(model.saturation.double())
        model.rate.copy_(_inverse_softplus(step / s if family == "sign" else step))
        model.forgetting.fill_(float(_inverse_softplus(torch.tensor(getattr(config, "forget", 1e-30), dtype=torch.float64))))
        model.head[-1].weight.zero_()
        model.head[-1].bias.copy_(torch.logit((traj.theta[0, 0] - low) / (high - low)).float())
    theta = model(model.features(seq.x, seq.u_h, seq.x_next, seq.goal))
    assert torch.allclose(theta[:, :-1].double(), traj.theta, atol=5e-4), (theta[:, :-1] - traj.theta).abs().max()
    assert (traj.theta[:, -1] - traj.theta[:, 0]).abs().max() > 0.05  # theta moved: the check is not of a constant


class ToyForm(RuleForm):
    """A form outside the package: the rule form with a halved step. Adding it takes one record."""

    def _step(self, z: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        return z + 0.5 * (super()._step(z, step) - z)


def test_a_new_form_is_one_record_and_runs_through_every_stage(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    toy = Form("toy", lambda cfg, task: ToyForm(cfg), "the rule at half its step", recurrent=True, filterable=True)
    monkeypatch.setitem(FORMS, "toy", toy)
    assert form_of("toy") is toy
    run_json("simulate", "--task", "lunar-lander", "--episodes", "6", "--set", "task.steps=5", "--store", str(store))
    fit = run_json("fit", "--epochs", "1", "--set", "fit.arch=toy", "--set", "fit.start=episode", "--set", "fit.response_episodes=4",
                   "--store", str(store))
    model, meta = model_io.read(Path(fit["artifact"]["path"]))
    assert isinstance(model, ToyForm) and isinstance(model, RecurrentForm) and meta["model_config"]["arch"] == "toy"
    run_json("predict", "--store", str(store))
    run_json("teach", "--planner", "mpc", "--set", "teach.mpc.horizon=2", "--set", "teach.mpc.iterations=1", "--store", str(store))
    out = run_json("evaluate", "--seeds", "1", "--episodes", "2", "--workers", "1", "--store", str(store))
    assert out["active-teach"]["theta_error_auc"] > 0

