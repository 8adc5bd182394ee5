"""PPO's warm start from the planner: its rollouts, the cloning of its corrections, and teach with teach.warm_start=mpc."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from midle_cli.cli import app
from midle_cli.coercion import build_task
from midle_cli.config import resolve
from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.learners import Learner, learner_config
from midle_cli.planning import Planner, PlannerSettings
from midle_cli.teaching import human_model
from midle_cli.teaching.mdp import TeachingMDP
from midle_cli.teaching.warm_start import Demonstrations, clone, planner_rollouts


def _arm(steps: int = 6, envs: int = 3, seed: int = 0) -> tuple:
    task = build_task("robot-arm", {"steps": steps})
    config = learner_config(task, None)
    human = human_model("true", task, learner=Learner(task, config))
    return task, TeachingMDP(task, human, 0.5, Draws.per_row(range(seed, seed + envs))), human


def test_rollouts_hold_the_planners_first_correction_and_the_discounted_return_to_go() -> None:
    task, mdp, human = _arm()
    planner = Planner(task, human, PlannerSettings(horizon=2, iterations=3), 0.5)
    gamma = 0.9
    demos = planner_rollouts(mdp, planner, episodes=5, gamma=gamma)  # two batches of 3 environments
    assert demos.obs.shape == (2 * 3 * 6, mdp.task.n + 4 + task.m + 1) and demos.episode_return.shape == (6,)
    assert demos.action.abs().max() <= 1.0 and demos.action.abs().max() > 0.05  # normalised, and the planner intervenes
    # the same MDP stepped again with the recorded corrections gives the same rewards: a plain loop's returns-to-go
    _, replay, _ = _arm()
    replay.reset()
    for batch in range(2):
        steps = [batch * 18 + t * 3 + torch.arange(3) for t in range(6)]
        rewards = [replay.step(demos.action[i].double()).reward for i in steps]
        for t in range(6):
            expected = sum(gamma ** (k - t) * rewards[k] for k in range(t, 6))
            assert torch.allclose(demos.ret[steps[t]].double(), expected, rtol=1e-5, atol=1e-6)
        assert torch.allclose(demos.episode_return[batch * 3:(batch + 1) * 3], torch.stack(rewards).sum(0))


def test_a_planner_of_horizon_zero_shows_passive_learn() -> None:
    task, mdp, human = _arm()
    demos = planner_rollouts(mdp, Planner(task, human, PlannerSettings(horizon=0), 0.5), episodes=3, gamma=1.0)
    assert torch.equal(demos.action, torch.zeros_like(demos.action))
    _, passive, _ = _arm()
    passive.reset()
    total = sum(passive.step(torch.zeros(3, task.m, dtype=torch.float64)).reward for _ in range(6))
    assert torch.allclose(demos.episode_return, total)


def test_cloning_fits_the_actors_mean_and_the_critic_and_sets_the_exploration() -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    from midle_cli.teaching.env import spaces

    task = build_task("robot-arm", {})
    obs_space, act_space = spaces(task)
    torch.manual_seed(0)
    policy = ActorCriticPolicy(obs_space, act_space, lambda _: 3e-4, net_arch=[64, 64])
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(1024, obs_space.shape[0], generator=g)
    target = torch.tanh(obs[:, :3] - 0.5 * obs[:, 3:6])  # a smooth map into [-1, 1], as the planner's corrections are
    ret = -5.0 - 3.0 * torch.tanh(obs[:, :2]).sum(-1)  # returns below zero with a spread, as the teaching rewards give
    demos = Demonstrations(obs, target, ret, ret[:8])
    with torch.no_grad():
        untrained = (policy.get_distribution(obs).distribution.mean - target).square().mean()
    fit = clone(policy, demos, epochs=30, log_std=math.log(0.3), seed=0, batch_size=128)
    with torch.no_grad():
        mean = policy.get_distribution(obs).distribution.mean
        value = policy.predict_values(obs)[:, 0]
    assert fit.action_mse == pytest.approx(float((mean - target).square().mean()), rel=1e-5)
    assert fit.action_mse < 0.05 * float(target.var()) and fit.action_mse < 0.05 * float(untrained)
    assert fit.value_mse == pytest.approx(float((value - ret).square().mean()), rel=1e-5) and fit.value_mse < 0.05 * float(ret.var())
    assert torch.allclose(policy.log_std.exp(), torch.full((3,), 0.3))


def _midle(*args: str) -> dict:
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def test_teach_with_a_warm_start_records_it_and_names_a_policy_of_its_own(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path / "store"))
    _midle("simulate", "--task", "robot-arm", "--episodes", "4", "--steps", "5", *s)
    _midle("fit", "--epochs", "1", *s)
    ppo = ("teach", "--baseline", "oracle", "--timesteps", "64", "--n-envs", "4", "--set", "teach.n_steps=16",
           "--set", "teach.batch_size=32", "--set", "teach.mpc.horizon=2", "--set", "teach.mpc.iterations=2", *s)
    plain = _midle(*ppo)
    assert _midle(*ppo, "--set", "teach.warm_start=none", "--set", "teach.warm_start_std=0.9")["up_to_date"]  # ignored without one
    warm = _midle(*ppo, "--set", "teach.warm_start=mpc", "--set", "teach.warm_start_episodes=4", "--set", "teach.warm_start_epochs=3")
    assert warm["artifact"]["id"] != plain["artifact"]["id"]
    info = json.loads((Path(warm["artifact"]["path"]) / "policy.json").read_text())
    record = info["training"]["warm_start"]
    assert record["episodes"] == 4 and record["steps"] == 4 * 5 and np.isfinite(record["action_mse"])
    assert "warm_start" not in json.loads((Path(plain["artifact"]["path"]) / "policy.json").read_text())["training"]
    other = _midle(*ppo, "--set", "teach.warm_start=mpc", "--set", "teach.warm_start_episodes=4", "--set", "teach.warm_start_epochs=3",
                   "--set", "teach.mpc.horizon=3")
    assert other["artifact"]["id"] != warm["artifact"]["id"]  # the planner it cloned names the policy


@pytest.mark.parametrize(("key", "value", "message"), [
    ("warm_start", "bc", r"teach.warm_start must be one of none, mpc, got 'bc'; fix: --set teach.warm_start=none"),
    ("warm_start_episodes", "0", r"teach.warm_start_episodes must be >= 1, got 0; fix: --set teach.warm_start_episodes=128 \(the default\)"),
    ("warm_start_std", "0", r"teach.warm_start_std must be > 0, got 0.0; fix: --set teach.warm_start_std=0.3 \(the default\)"),
])
def test_bad_warm_start_settings_are_usage_errors(key: str, value: str, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        resolve("teach", sets=[f"teach.{key}={value}"], env={}, uses_learner=False)
