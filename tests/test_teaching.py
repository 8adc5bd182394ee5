"""The teaching MDP: SB3's checker, the batched env against single envs, modes and robots."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv

from midle_cli.draws import Draws
from midle_cli.learners import Learner, learner_config
from midle_cli.model import ModelConfig
from midle_cli.model.forms.transformer import TransformerForm
from midle_cli.rollout import rollout
from midle_cli.tasks import TASKS
from midle_cli.teaching import TeachingEnv, TeachingMDP, TeachingVecEnv, human_model
from midle_cli.teaching.human import HUMANS, HumanModel
from midle_cli.teaching.metrics import episode_summary, step_metrics
from midle_cli.teaching.robots import PassiveRobot, PolicyRobot


def untrained_model(task) -> TransformerForm:
    layout = task.layout
    torch.manual_seed(0)
    return TransformerForm(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, d_model=16, d_ff=32, encoder_hidden=16))


def human(task, kind: str) -> HumanModel:
    """The robot's model of the human of ``kind`` on ``task``: an untrained f_phi, the task's default learner, or a static theta."""
    return human_model(kind, task, f_phi=untrained_model(task), learner=Learner(task, learner_config(task, None)), members=True)


@pytest.mark.parametrize("name", list(TASKS))
@pytest.mark.parametrize("kind", HUMANS)
def test_single_environment_passes_sb3_check_env(name: str, kind: str) -> None:
    task = TASKS[name]().replace(steps=6)
    check_env(TeachingEnv(task, human(task, kind), 0.5, seed=0), warn=True)


@pytest.mark.parametrize("name, kind", [("lunar-lander", "fitted"), ("robot-arm", "true"), ("goal-influence", "static")])
def test_batched_env_matches_a_dummy_vec_env_of_single_envs(name: str, kind: str) -> None:
    task = TASKS[name]().replace(steps=7)
    model = human(task, kind)
    N = 5
    batched = TeachingVecEnv(task, model, 0.5, N, seed=11)
    single = DummyVecEnv([lambda i=i: TeachingEnv(task, model, 0.5, seed=11 + i) for i in range(N)])
    assert np.allclose(batched.reset(), single.reset(), atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(16):  # two episode ends with auto-reset
        a = rng.uniform(-1.0, 1.0, (N, task.m)).astype(np.float32)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = batched.step(a), single.step(a)
        assert np.allclose(o1, o2, atol=1e-5) and np.allclose(r1, r2, atol=1e-5) and (d1 == d2).all()
        if d1.any():
            for k in range(N):
                assert np.allclose(i1[k]["terminal_observation"], i2[k]["terminal_observation"], atol=1e-5)
                assert i1[k]["TimeLimit.truncated"] is False and i2[k]["TimeLimit.truncated"] is False


def test_a_static_human_never_changes_theta_and_the_true_one_follows_the_learner() -> None:
    task = TASKS["lunar-lander"]().replace(steps=5)
    static = TeachingMDP(task, human(task, "static"), 0.5, Draws.per_row(range(3)))
    static.reset()
    for _ in range(4):
        static.step(torch.ones(3, 1))
    assert torch.equal(static.theta, torch.tensor(task.theta_0, dtype=torch.float64).expand(3, -1))
    true = TeachingMDP(task, human(task, "true"), 0.5, Draws.per_row(range(3)))
    true.reset()
    before = true.theta.clone()
    true.step(torch.ones(3, 1))
    assert not torch.equal(true.theta, before)


def test_reward_is_the_papers_teaching_reward() -> None:
    task = TASKS["lunar-lander"]().replace(steps=5)
    mdp = TeachingMDP(task, human(task, "static"), 0.5, Draws.per_row([0]))
    mdp.reset()
    u_h = mdp.u_h.clone()
    result = mdp.step(torch.tensor([[0.6]], dtype=torch.float64))
    # r = -||theta - theta*||^2 - ||u - uH||^2 with u - uH = alpha * bound * 0.6
    expected = -(task.theta_0[0] - task.theta_star[0]) ** 2 - (0.5 * task.action_bound * 0.6) ** 2
    assert float(result.reward[0]) == pytest.approx(expected, abs=1e-12)
    assert u_h.shape == (1, 1)


def test_corrections_beyond_the_bound_are_clipped() -> None:
    task = TASKS["lunar-lander"]().replace(steps=5)
    a, b = (TeachingMDP(task, human(task, "static"), 0.5, Draws.per_row([0])) for _ in range(2))
    a.reset()
    b.reset()
    assert torch.equal(a.step(torch.tensor([[50.0]])).reward, b.step(torch.tensor([[1.0]])).reward)


def test_robots_believe_what_they_may_know() -> None:
    task = TASKS["robot-arm"]().replace(steps=6)
    E = 4
    state, theta0 = task.initial(E, Draws.shared(0), demo=False)
    learner = Learner(task, learner_config(task, None))
    zero = lambda obs: np.zeros((obs.shape[0], task.m), np.float32)  # noqa: E731
    model = untrained_model(task)
    kinds = {"model": human_model("fitted", task, f_phi=model), "truth": human_model("true", task, learner=learner),
             "prior": human_model("static", task)}
    robots: dict = {k: PolicyRobot(task, zero, h, h.begin(theta0)) for k, h in kinds.items()} | {"passive": PassiveRobot()}
    trajs = {k: rollout(task, learner, r, state, theta0, 6, 0.5, Draws.shared(1)) for k, r in robots.items()}
    assert torch.equal(trajs["truth"].theta_hat, trajs["truth"].theta)
    assert torch.equal(trajs["prior"].theta_hat, theta0[:, None].expand(-1, 6, -1))
    assert torch.isnan(trajs["passive"].theta_hat).all()
    with torch.no_grad():
        steps = model.features(trajs["model"].x, trajs["model"].u_h, trajs["model"].x_next, trajs["model"].goal)
        whole = model(steps)[:, :-1]
    assert torch.allclose(trajs["model"].theta_hat, whole, atol=1e-5), "online tracking equals the whole-sequence model"
    # with zero corrections every robot leaves the human alone: identical trajectories
    assert torch.equal(trajs["model"].u, trajs["passive"].u)


def test_step_metrics_against_a_plain_loop() -> None:
    task = TASKS["lunar-lander"]().replace(steps=5)
    state, theta0 = task.initial(3, Draws.shared(0), demo=False)
    traj = rollout(task, Learner(task, learner_config(task, None)), PassiveRobot(), state, theta0, 5, 0.5, Draws.shared(2))
    m = step_metrics(task, traj)
    s = episode_summary(m)
    from midle_cli.tasks import TaskState

    for e in range(3):
        for t in range(5):
            st = TaskState(traj.x[e : e + 1, t], traj.phase[e : e + 1, t], traj.goal[e : e + 1, t])
            u_star = task.optimal_action(st)[0]
            assert float(m.action_optimality[e, t]) == pytest.approx(float((traj.u_h[e, t] - u_star).norm()), abs=1e-12)
            assert float(m.theta_error[e, t]) == pytest.approx(abs(float(traj.theta[e, t, 0]) - task.theta_star[0]), abs=1e-12)
        assert float(s.theta_error_auc[e]) == pytest.approx(float(m.theta_error[e].sum()), abs=1e-12)
    assert (m.effort == 0).all()


def test_the_mdp_scores_each_step_against_that_steps_goal_when_goals_follow_a_clock() -> None:
    """On preference influence the goal moves on after every reach: the step that ends a reach is scored against its own goal."""
    task = TASKS["preference-influence"]()
    mdp = TeachingMDP(task, human(task, "static"), 0.5, Draws.per_row([0, 1]))
    mdp.reset()
    q_star = np.array(task.theta_star)
    for t in range(task.reach_steps + 1):
        x, u_h, goal = mdp.state.x.numpy(), mdp.u_h.numpy(), np.array(task.goals[(t // task.reach_steps) % len(task.goals)])
        result = mdp.step(torch.zeros(2, 3))
        e = x + task.B * u_h - goal  # zero correction: u = uH, x' = x + B u
        expected = -(e * e * q_star).sum(-1) - task.R * (u_h * u_h).sum(-1)
        assert np.allclose(result.reward.numpy(), expected, atol=1e-12), f"step {t}"
    assert np.allclose(mdp.state.goal.numpy(), np.array(task.goals[1]))  # the clock did move the goal on



def test_a_networks_deterministic_action_is_predicts_to_the_bit() -> None:
    """The served and evaluated robots call the PPO network directly; its answers equal SB3's predict, clipped the same."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    from midle_cli.teaching.env import spaces
    from midle_cli.teaching.robots import deterministic

    torch.manual_seed(0)
    observations, actions = spaces(TASKS["robot-arm"]())
    network = ActorCriticPolicy(observations, actions, lambda _: 0.0)
    obs = np.random.default_rng(0).normal(0.0, 3.0, size=(5, observations.shape[0])).astype(np.float32)
    with torch.no_grad():
        network.action_net.bias.copy_(torch.tensor([0.8, 1.5, -2.0]))  # two past the bound: the clip is part of the answer
    expected = network.predict(obs, deterministic=True)[0]
    got = deterministic(network)(obs)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)
    assert (np.abs(expected) == 1.0).any() and (np.abs(expected) < 1.0).any()
