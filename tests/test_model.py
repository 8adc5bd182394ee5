"""f_phi: shapes, causality, bounds, the incremental form, and training on a reduced problem."""

from __future__ import annotations

import pytest
import torch
from model_steps import online_thetas, random_steps

from midle_cli.corrections import demo_robot
from midle_cli.learners import Learner, learner_config
from midle_cli.model import ModelConfig, Sequences, TrainConfig, build_model, pad_episodes, score, train
from midle_cli.model.forms.transformer import TransformerForm
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import TASKS, TaskState
from midle_cli.tasks.goal_influence import GoalInfluence

f64 = torch.float64


def model_for(task, **sizes) -> TransformerForm:
    layout = task.layout
    torch.manual_seed(0)
    return TransformerForm(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, **sizes))


def test_shapes_and_bounds_for_every_task() -> None:
    for cls in TASKS.values():
        task = cls()
        model = model_for(task)
        theta = model(5.0 * random_steps(3, 7, model.cfg.step_features))
        assert theta.shape == (3, 8, task.layout.dim) and theta.dtype == f64
        low, high = torch.tensor(task.layout.low, dtype=f64), torch.tensor(task.layout.high, dtype=f64)
        assert (theta >= low).all() and (theta <= high).all()


def test_beliefs_stay_on_the_simplex() -> None:
    model = model_for(GoalInfluence())
    theta = model(10.0 * random_steps(4, 6, model.cfg.step_features))
    assert (theta >= 0).all() and (theta.sum(-1) <= 1 + 1e-9).all()


def test_a_future_step_never_changes_an_earlier_theta() -> None:
    model = model_for(TASKS["robot-arm"]())
    steps = random_steps(2, 10, model.cfg.step_features)
    base = model(steps)
    changed = steps.clone()
    changed[:, 6] += 3.0  # step 6 may only influence theta_7 and later
    after = model(changed)
    assert torch.equal(after[:, :7], base[:, :7])
    assert not torch.allclose(after[:, 7], base[:, 7])


def test_theta0_does_not_depend_on_any_step() -> None:
    model = model_for(TASKS["lunar-lander"]())
    a, b = model(random_steps(1, 5, 5, seed=1)), model(random_steps(1, 5, 5, seed=2))
    assert torch.equal(a[:, 0], b[:, 0])


def test_incremental_tracking_equals_the_whole_sequence() -> None:
    model = model_for(TASKS["robot-arm"]()).eval()
    steps = random_steps(3, 12, model.cfg.step_features)
    whole = model(steps)
    assert torch.allclose(online_thetas(model, steps), whole, atol=1e-5)


def test_padding_at_the_end_leaves_real_steps_unchanged() -> None:
    task = TASKS["lunar-lander"]()
    model = model_for(task)
    g = torch.Generator().manual_seed(0)
    cols = {k: torch.randn(9, w, generator=g, dtype=f64).numpy() for k, w in (("x", 2), ("u_h", 1), ("x_next", 2), ("goal", 2))}
    seq = pad_episodes(cols, [4, 5])
    assert seq.mask.tolist() == [[True] * 4 + [False], [True] * 5]
    s = score(model, task, seq)
    alone = pad_episodes({k: v[:4] for k, v in cols.items()}, [4])
    assert torch.allclose(score(model, task, alone).loglik[0], s.loglik[0, :4])
    assert (s.loglik[0, 4] == 0).all()


def test_training_raises_likelihood_and_tracks_theta_on_a_reduced_problem() -> None:
    task = TASKS["robot-arm"]().replace(steps=30, demo_theta0_spread=0.0)  # one prior, as in the paper
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(40, g, demo=True)
    traj = rollout(task, Learner(task, learner_config(task, None)), RandomCorrection(task, task.assist_scale, g), state, theta0, 30, 0.5, g)
    seq = Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(40, 30, dtype=torch.bool), traj.theta)
    train_seq, val_seq = seq.select(torch.arange(32)), seq.select(torch.arange(32, 40))
    model = model_for(task, d_model=32, d_ff=64, encoder_hidden=32)
    model.set_feature_scale(train_seq)
    _, curve, best = train(model, task, train_seq, val_seq, TrainConfig(epochs=25, patience=25))
    assert curve[best].val_loglik > curve[0].val_loglik + 1.0
    assert curve[best].theta_error <= 0.5 * curve[0].theta_error
    assert curve[best].theta_error <= 0.7 * curve[best].theta_error_reference


def _with_confidence(task, plain: TransformerForm, arch: str, floor: float = 0.1) -> TransformerForm:
    """A model with a confidence head whose theta outputs carry ``plain``'s weights (the head's extra row kept as drawn)."""
    layout = task.layout
    torch.manual_seed(1)
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch=arch, confidence=floor))
    own = model.state_dict()
    for name, value in plain.state_dict().items():
        if own[name].shape != value.shape:  # the last layer of the head (or the rule): one more output row
            own[name][: value.shape[0]] = value
        else:
            own[name] = value
    model.load_state_dict(own)
    return model


@pytest.mark.parametrize("arch", ["transformer", "rule"])
def test_a_confidence_head_leaves_theta_as_it_was_and_keeps_its_share_of_beta_within_the_floor(arch: str) -> None:
    task = TASKS["robot-arm"]()
    layout = task.layout
    torch.manual_seed(0)
    plain = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, arch=arch))
    if arch == "rule":  # an untrained rule never moves theta: give its last layer weights so that it does
        torch.nn.init.normal_(plain.rule[-1].weight, std=0.3)
    model = _with_confidence(task, plain, arch)
    if arch == "rule":  # and its confidence row, which also starts at zero
        with torch.no_grad():
            model.rule[-1].weight[-1].normal_(std=0.3)
    steps = 3.0 * random_steps(3, 9, model.cfg.step_features)
    theta, scale = model.with_scale(steps)
    assert plain.with_scale(steps)[1] is None and model.cfg.outputs == plain.cfg.outputs + 1
    assert torch.allclose(theta, plain(steps), atol=1e-6) and torch.equal(theta, model(steps))
    assert scale is not None and scale.shape == (3, 10) and (scale >= 0.1).all() and (scale <= 1.0).all()
    assert scale.std() > 1e-3  # it answers the steps, not a constant
    assert torch.allclose(online_thetas(model.eval(), steps), theta, atol=1e-5)


def test_the_fit_scores_each_command_at_its_own_predicted_rationality() -> None:
    task = TASKS["lunar-lander"]()
    torch.manual_seed(0)
    model = _with_confidence(task, model_for(task), "transformer", floor=0.2)
    g = torch.Generator().manual_seed(3)
    cols = {k: torch.randn(10, w, generator=g, dtype=f64).numpy() for k, w in (("x", 2), ("u_h", 1), ("x_next", 2), ("goal", 2))}
    seq = pad_episodes(cols, [6, 4])
    s = score(model, task, seq)
    assert s.scale is not None and s.scale.shape == (2, 6)
    for b, t in ((0, 0), (0, 5), (1, 3)):  # one command at a time, under a task whose beta is beta_hat_t
        state = TaskState(seq.x[b, t][None], torch.zeros(1, dtype=torch.int64), seq.goal[b, t][None])
        alone = task.replace(beta=task.beta * float(s.scale[b, t])).log_likelihood(s.theta[b, t][None], state, seq.u_h[b, t][None])
        assert torch.allclose(s.loglik[b, t], alone[0], rtol=1e-10, atol=1e-10)


def _structured_demos(task, episodes: int, seed: int) -> Sequences:
    g = torch.Generator().manual_seed(seed)
    state, theta0 = task.initial(episodes, g, demo=True)
    robot = demo_robot("structured", task, state, g)
    traj = rollout(task, Learner(task, learner_config(task, None)), robot, state, theta0, task.steps, 0.5, g)
    return Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(traj.x.shape[:2], dtype=torch.bool), traj.theta)


@pytest.mark.slow  # two 30-epoch fits, about a minute each on a busy core
def test_the_fitted_confidence_is_low_at_the_start_of_demos_whose_theta0_is_spread_and_rises_as_theta_shows() -> None:
    first, last = {}, {}
    for spread in (0.5, 0.0):  # the lander's default jitter of theta_0, and one shared prior
        task = TASKS["lunar-lander"]().replace(demo_theta0_spread=spread)
        seq = _structured_demos(task, 48, seed=0)
        train_seq, val_seq = seq.select(torch.arange(40)), seq.select(torch.arange(40, 48))
        layout = task.layout
        torch.manual_seed(0)
        model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, arch="rule", encoder_hidden=32, confidence=0.01))
        model.set_feature_scale(train_seq)
        train(model, task, train_seq, val_seq, TrainConfig(epochs=30, patience=30))
        with torch.no_grad():
            scale = score(model, task, val_seq).scale
        assert scale is not None
        first[spread], last[spread] = float(scale[:, 0].mean()), float(scale[:, -1].mean())
    # Measured: 0.18 with the spread against 0.47 with one prior at t = 0; both above 0.98 at the last step.
    assert first[0.5] < 0.5 * first[0.0]
    assert last[0.5] > 0.9 and last[0.5] > 3.0 * first[0.5]
