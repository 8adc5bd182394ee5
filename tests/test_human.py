"""The robot's model of the human: one protocol, checked on every kind where the MDP, a policy's robot and the planner use it.

On one seed, for each kind of HUMANS: the teaching MDP's step moves theta as the model's ``update`` does; a
policy's robot at evaluation tracks what the model's ``observe`` gives; the planner's predicted return of a
one-step plan is the MDP's reward for that correction.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from midle_cli.draws import Draws
from midle_cli.learners import Learner, learner_config
from midle_cli.model import ModelConfig, build_model
from midle_cli.planning import Planner, PlannerSettings
from midle_cli.tasks import TASKS, Task
from midle_cli.teaching import HUMANS, TeachingMDP, human_model
from midle_cli.teaching.human import HumanModel
from midle_cli.teaching.robots import PolicyRobot


def human(task: Task, kind: str) -> HumanModel:
    layout = task.layout
    torch.manual_seed(0)
    f_phi = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, d_model=16, n_heads=2, n_layers=1,
                                    d_ff=16, encoder_hidden=16, arch="rule"), task)
    with torch.no_grad():
        for p in f_phi.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    return human_model(kind, task, f_phi=f_phi, learner=Learner(task, learner_config(task, None)))


@pytest.mark.parametrize("kind", HUMANS)
@pytest.mark.parametrize("name", ["lunar-lander", "robot-arm"])
def test_the_mdp_the_evaluation_robot_and_the_planner_agree_on_one_step(name: str, kind: str) -> None:
    task = TASKS[name]().replace(steps=4)
    model = human(task, kind)
    mdp = TeachingMDP(task, model, 0.5, Draws.per_row(range(3)))
    mdp.reset()
    s0, state, u_h = mdp.s, mdp.state, mdp.u_h
    a = torch.tensor([[0.4] * task.m, [-0.7] * task.m, [0.1] * task.m], dtype=torch.float64)
    result = mdp.step(a)
    u = u_h + 0.5 * task.action_bound * a
    next_state = mdp.state
    with torch.no_grad():
        expected = model.theta(model.update(s0, state, u_h, u, next_state))
    assert torch.equal(mdp.theta, expected)  # the MDP's step is the model's update
    # a policy's robot at evaluation: shown the true theta (only the true learner's model reads it), then the observed step
    robot = PolicyRobot(task, lambda obs: np.zeros((obs.shape[0], task.m), np.float32), model, s0)
    robot.act(0, state, u_h, model.theta(s0))
    robot.observe(state, u_h, u, next_state)
    robot.act(1, next_state, mdp.u_h, expected)
    tracked = robot.belief()
    assert tracked is not None and torch.allclose(tracked, expected, atol=1e-12)
    # the planner's predicted return of the one-step plan a is the MDP's reward for a (the task's own r_R)
    planner = Planner(task, model, PlannerSettings(horizon=1), 0.5)
    with torch.no_grad():
        j = planner.predicted_return(s0, state, u_h, a[:, None, :])
    assert torch.allclose(j, result.reward, atol=1e-10)


def test_the_true_model_reads_the_true_theta_and_the_others_ignore_it() -> None:
    task = TASKS["robot-arm"]()
    state, theta0 = task.initial(2, Draws.shared(0), demo=False)
    shown = theta0 + 0.05
    for kind in HUMANS:
        model = human(task, kind)
        s = model.begin(theta0)
        expected = shown if kind == "true" else model.theta(s)
        assert torch.equal(model.theta(model.sync(s, shown)), expected), kind


def test_an_unknown_kind_is_refused() -> None:
    with pytest.raises(ValueError, match="one of fitted, true, static"):
        human_model("psychic", TASKS["lunar-lander"]())


def test_the_members_model_runs_one_member_per_episode_and_refuses_planning() -> None:
    task = TASKS["lunar-lander"]()
    from midle_cli.model import ModelEnsemble

    layout = task.layout
    members = [build_model(ModelConfig(task.n, task.m, layout.low, layout.high, arch="rule", d_model=8, encoder_hidden=8), task)
               for _ in range(2)]
    model = human_model("fitted", task, f_phi=ModelEnsemble(members), members=True)
    s = model.begin(torch.zeros(6, 1), Draws.per_row(range(6)))
    with pytest.raises(ValueError, match="plan through the ensemble's mean"):
        model.repeat(s, 2)
    with pytest.raises(ValueError, match="needs the episodes' draws"):
        model.begin(torch.zeros(6, 1))
    assert isinstance(human_model("fitted", task, f_phi=ModelEnsemble(members)), type(human_model("fitted", task, f_phi=members[0])))
