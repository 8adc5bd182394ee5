"""Evaluate's people and random streams (teaching/people.py): theta_0 drawn as the demos', seeds apart from teach's environments."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from scipy import stats

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.config import EvaluateConfig
from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.identity import recorded
from midle_cli.learners import Learner, learner_config
from midle_cli.rollout import rollout
from midle_cli.stages.evaluate import run_job
from midle_cli.tasks import LunarLander, RobotArm, Task
from midle_cli.teaching import TeachingVecEnv, human_model
from midle_cli.teaching.human import STATIC
from midle_cli.teaching.people import EVALUATION_STREAM_OFFSET, PEOPLE_STREAM_OFFSET
from midle_cli.teaching.robots import PassiveRobot

SEEDS, EPISODES = (0, 1, 2), 40


def passive(task: Task, people: str, streams: str, seeds: tuple[int, ...] = SEEDS, episodes: int = EPISODES) -> dict[str, np.ndarray]:
    """Evaluate's Passive Learn job over ``seeds`` under the given settings (the task's default learner)."""
    spec: dict[str, Any] = {
        "baseline": "passive-learn", "seed": seeds[0], "seeds": list(seeds), "episodes": episodes, "task": TaskRecord.of(task).to_json(),
        "learner": learner_config(task, None).to_json(), "alpha": 0.5, "physics": "linear", "random_scale": None, "policy": None,
        "info": None, "model": None, "people": people, "streams": streams}
    return run_job(spec)


def first(rows: dict[str, np.ndarray], key: str, task: Task) -> np.ndarray:
    """The value of ``key`` at t = 0 of every episode (seed-major)."""
    return rows[key][rows["t"] == 0].reshape(-1, rows[key].shape[-1] if rows[key].ndim > 1 else 1)


@pytest.mark.parametrize("task", [LunarLander(), RobotArm()], ids=["lunar-lander", "robot-arm"])
def test_demos_people_start_with_the_demos_spread_around_the_tasks_theta_0(task: Task) -> None:
    theta0 = first(passive(task, "demos", "separate"), "theta", task)
    centre, s = np.asarray(task.theta_0), task.demo_theta0_spread
    low, high = np.maximum(centre - s, task.layout.low), np.minimum(centre + s, task.layout.high)
    assert theta0.shape == (len(SEEDS) * EPISODES, task.layout.dim)
    for j in range(task.layout.dim):  # each entry uniform on [theta_0 - s, theta_0 + s] (within the bounds there)
        inside = theta0[:, j][(theta0[:, j] > low[j]) & (theta0[:, j] < high[j])]
        assert stats.kstest(inside, stats.uniform(low[j], high[j] - low[j]).cdf).pvalue > 0.01
        assert theta0[:, j].min() >= low[j] and theta0[:, j].max() <= high[j] and np.ptp(theta0[:, j]) > s
    # ... which is how simulate draws a demo's theta_0 (task.initial with demo=True), the same distribution
    _, demo = task.initial(len(SEEDS) * EPISODES, torch.Generator().manual_seed(5), demo=True)
    assert stats.ks_2samp(theta0[:, 0], demo[:, 0].numpy()).pvalue > 0.01
    prior = first(passive(task, "prior", "separate"), "theta", task)
    assert np.array_equal(prior, np.broadcast_to(centre, prior.shape))


def test_people_differ_in_theta_0_alone_and_each_setting_reproduces_its_rollout_from_its_streams() -> None:
    task = LunarLander()
    seeds = (3, 4)
    runs = {(p, s): passive(task, p, s, seeds, 5) for p in ("demos", "prior") for s in ("separate", "shared")}
    for streams in ("separate", "shared"):  # the people's draws come from a stream of their own: start states do not move
        assert np.array_equal(first(runs[("demos", streams)], "x", task), first(runs[("prior", streams)], "x", task))
    learner = Learner(task, learner_config(task, None))
    for (people, streams), rows in runs.items():
        for seed in seeds:  # seed s on Generator(s) (shared) or Generator(s + offset), as written out here
            draws = Draws.shared(seed + (EVALUATION_STREAM_OFFSET if streams == "separate" else 0))
            state, theta0 = task.initial(5, draws, demo=False)
            if people == "demos":
                theta0 = task.initial_theta(5, Draws.shared(seed + PEOPLE_STREAM_OFFSET), demo=True)
            traj = rollout(task, learner, PassiveRobot(), state, theta0, task.steps, 0.5, draws)
            got = rows["theta"][rows["seed"] == seed]
            assert np.allclose(got, traj.theta.reshape(-1, 1).numpy(), rtol=0, atol=1e-12), (people, streams, seed)


def test_evaluation_seed_0_and_teachs_environment_0_start_apart_unless_the_streams_are_shared() -> None:
    task = LunarLander()
    env = TeachingVecEnv(task, human_model(STATIC, task), 0.5, num_envs=4, seed=0)  # teach --seed 0's environments
    env.reset()
    teach_x0 = env.mdp.state.x.numpy()  # (4, n) each environment's first start state
    separate = first(passive(task, "prior", "separate", (0, 1, 2, 3), 1), "x", task)
    shared = first(passive(task, "prior", "shared", (0, 1, 2, 3), 1), "x", task)
    assert np.array_equal(shared[0], teach_x0[0])  # what streams = shared keeps: seed 0's first person is env 0's first start
    assert not np.isclose(separate, teach_x0).all(axis=1).any()
    assert np.abs(separate[:, 0] - teach_x0[:, 0]).min() > 1e-6


def test_only_a_value_other_than_the_old_behaviour_enters_an_evaluations_id() -> None:
    old = recorded(EvaluateConfig(people="prior", streams="shared"))
    assert "people" not in old and "streams" not in old  # ids and config.json of evaluations made before the settings stay
    new = recorded(EvaluateConfig())
    assert (new["people"], new["streams"]) == ("demos", "separate")
    assert {k: v for k, v in new.items() if k not in ("people", "streams")} == old
    assert recorded(EvaluateConfig(streams="shared"))["people"] == "demos" and "streams" not in recorded(EvaluateConfig(streams="shared"))


@pytest.mark.parametrize("key, value", [("people", "everyone"), ("streams", "one")])
def test_an_unknown_value_is_a_usage_error_naming_the_values(key: str, value: str) -> None:
    with pytest.raises(UsageError, match=rf"evaluate.{key} must be one of .*, got '{value}'; fix: --set evaluate.{key}="):
        EvaluateConfig(**{key: value}).validate()
