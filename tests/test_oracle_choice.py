"""The Oracle as the better of several robots (teaching/oracle_choice.py, teach.oracle_seeds): scores, the choice, the policy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from midle_cli.artifacts import policy_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.cli import app
from midle_cli.config import TeachConfig
from midle_cli.draws import Draws
from midle_cli.errors import UsageError
from midle_cli.identity import recorded
from midle_cli.learners import Learner, LearnerConfig, learner_config
from midle_cli.planning import Planner, PlannerSettings, PlanningRobot
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import LunarLander
from midle_cli.teaching.human import TRUE, human_model
from midle_cli.teaching.oracle_choice import ORACLE_SEED_STRIDE, SELECTION_STREAM_OFFSET, Candidate, choose, held_out_auc
from midle_cli.teaching.robots import PassiveRobot, PolicyRobot

SMALL_TEACH = ("--timesteps", "256", "--n-envs", "8", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64")


def midle(*args: str) -> dict:
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def by_hand(task: LunarLander, learner: Learner, robot, seed: int, episodes: int) -> float:
    """The held-out score written out: evaluation starts and demo-spread theta_0 from teach seed + the offset, one stream."""
    draws = Draws.shared(seed + SELECTION_STREAM_OFFSET)
    state, theta_task = task.initial(episodes, draws, demo=False)
    assert torch.equal(theta_task, task.tensor(task.theta_0).expand(episodes, -1))
    theta0 = task.initial_theta(episodes, draws, demo=True)
    traj = rollout(task, learner, robot(theta0), state, theta0, task.steps, 0.5, draws)
    return float((traj.theta - task.tensor(task.theta_star)).norm(dim=-1).sum(1).mean())


def test_the_score_is_the_mean_theta_error_auc_on_the_held_out_people_and_the_lowest_is_chosen() -> None:
    task = LunarLander(steps=6)  # short episodes and few iterations: the planner's cost grows with steps x horizon x iterations
    learner = Learner(task, learner_config(task, None))
    human = human_model(TRUE, task, learner=learner)
    planner = PlannerSettings(horizon=task.steps, iterations=2)
    candidates = [
        Candidate({"planner": "passive"}, lambda theta0: PassiveRobot()),
        Candidate({"planner": "random"}, lambda theta0: RandomCorrection(task, 0.5, Draws.shared(9))),
        Candidate({"planner": "mpc"}, lambda theta0: PlanningRobot(Planner(task, human, planner, 0.5), human.begin(theta0))),
        Candidate({"planner": "passive again"}, lambda theta0: PassiveRobot()),
    ]
    best, choice = choose(task, learner, candidates, 0.5, seed=3, episodes=8)
    scores = [c["theta_error_auc"] for c in choice["candidates"]]
    for c, score in zip(candidates, scores):
        assert score == pytest.approx(by_hand(task, learner, c.robot, 3, 8), abs=1e-6)
    assert best == int(np.argmin(scores)) == 2 and choice["chosen"] == 2  # the planner teaches; passive and random do not
    assert scores[0] == scores[3] and scores[2] < 0.9 * scores[0]  # 6 steps: the planner ends about a fifth lower
    assert choice["stream"] == 3 + SELECTION_STREAM_OFFSET and choice["episodes"] == 8
    tie = [candidates[3], candidates[0]]  # equal scores: the earlier candidate
    assert choose(task, learner, tie, 0.5, seed=3, episodes=8)[0] == 0
    # another teach seed holds other people
    assert held_out_auc(task, learner, candidates[0].robot, 0.5, seed=4, episodes=8) != pytest.approx(scores[0], abs=1e-9)


def test_oracle_seeds_counts_in_the_id_only_for_the_oracle_trained_with_ppo() -> None:
    assert "oracle_seeds" not in recorded(TeachConfig(baseline="oracle"))  # the old policies' ids stay
    assert recorded(TeachConfig(baseline="oracle", oracle_seeds=3))["oracle_seeds"] == 3
    assert "oracle_seeds" not in recorded(TeachConfig(baseline="active-teach", oracle_seeds=3))  # a study's teach block serves both
    assert "oracle_seeds" not in recorded(TeachConfig(baseline="oracle", oracle_seeds=3, planner="mpc"))
    # the whole-episode planner is a candidate, so its settings count too (and stay out of a single PPO Oracle's id)
    assert "mpc" in recorded(TeachConfig(baseline="oracle", oracle_seeds=3)) and "mpc" not in recorded(TeachConfig(baseline="oracle"))


@pytest.mark.parametrize("value, message", [(0, "teach.oracle_seeds must be in 1..16, got 0"), (17, "must be in 1..16, got 17")])
def test_a_bad_oracle_seeds_is_a_usage_error(value: int, message: str) -> None:
    with pytest.raises(UsageError, match=rf"{message}; fix: --set teach.oracle_seeds=3"):
        TeachConfig(baseline="oracle", oracle_seeds=value).validate()


def test_the_highest_candidate_seed_must_fit_ppos_32_bit_seed() -> None:
    top = 2**32 - 64 - 2 * ORACLE_SEED_STRIDE
    TeachConfig(baseline="oracle", oracle_seeds=3, seed=top).validate()
    with pytest.raises(UsageError, match=rf"teach.seed must be in 0..{top}"):
        TeachConfig(baseline="oracle", oracle_seeds=3, seed=top + 1).validate()


@pytest.fixture(scope="module")
def lander(tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("oracle") / "store"
    midle("simulate", "--episodes", "10", "--steps", "8", "--store", str(store))
    midle("fit", "--epochs", "2", "--store", str(store))
    return store


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_teach_keeps_the_best_of_its_ppo_seeds_and_the_whole_episode_planner(lander: Path) -> None:
    s = ("--store", str(lander))
    one = midle("teach", "--baseline", "oracle", *SMALL_TEACH, *s)
    out = midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--set", "teach.oracle_seeds=2", "--set", "teach.mpc.iterations=2", *s)
    assert out["artifact"]["id"] != one["artifact"]["id"]
    folder = Path(out["artifact"]["path"])
    info = policy_io.read_info(folder)
    choice = info["oracle_choice"]
    kinds = [(c["planner"], c.get("seed")) for c in choice["candidates"]]
    assert kinds == [("ppo", 0), ("ppo", ORACLE_SEED_STRIDE), ("mpc", None)]
    scores = [c["theta_error_auc"] for c in choice["candidates"]]
    assert choice["chosen"] == int(np.argmin(scores))
    task = TaskRecord.from_json(info["task"], "policy").build()
    learner = Learner(task, LearnerConfig.from_json(info["learner"]))
    human = human_model(TRUE, task, learner=learner)
    whole = choice["candidates"][2]["mpc"]
    assert whole["horizon"] == task.steps == 8 and whole["iterations"] == 2
    planned = by_hand(task, learner, lambda theta0: PlanningRobot(Planner(task, human, PlannerSettings(**whole), 0.5), human.begin(theta0)),
                      0, choice["episodes"])
    assert scores[2] == pytest.approx(planned, abs=1e-5)
    # PPO seed 0 is the policy teach trains alone: its score is that policy's, re-run here
    net = policy_io.read_network(Path(one["artifact"]["path"]), policy_io.read_info(Path(one["artifact"]["path"])))
    alone = by_hand(task, learner, lambda theta0: PolicyRobot(task, lambda o: net.predict(o, deterministic=True)[0], human,
                                                              human.begin(theta0)), 0, choice["episodes"])
    assert scores[0] == pytest.approx(alone, abs=1e-5)
    # 256 PPO steps teach little: the planner wins, and the policy is that planner
    assert choice["chosen"] == 2 and info["policy_type"] == "mpc" and info["mpc"] == whole and not (folder / "policy.pt").exists()
    evaluation = midle("evaluate", "--seeds", "2", "--episodes", "2", "--workers", "1", "--policy", out["artifact"]["id"], *s)
    steps = pd.read_parquet(Path(evaluation["artifact"]["path"]) / "steps.parquet")
    assert (steps[steps.baseline == "oracle"].effort > 0).any()
    assert midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--set", "teach.oracle_seeds=2", "--set", "teach.mpc.iterations=2",
                 *s)["up_to_date"]


def test_where_a_ppo_seed_wins_the_policy_is_that_seeds_network(lander: Path) -> None:
    s = ("--store", str(lander))
    weak = ("--set", "teach.mpc.iterations=1", "--set", "teach.mpc.step_size=0.001")  # a planner that barely moves from uR = uH
    out = midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--set", "teach.oracle_seeds=2", *weak, *s)
    folder = Path(out["artifact"]["path"])
    info = policy_io.read_info(folder)
    choice = info["oracle_choice"]
    scores = [c["theta_error_auc"] for c in choice["candidates"]]
    assert choice["chosen"] == int(np.argmin(scores)) == 1 and info["policy_type"] == "sb3-actor-critic" and "mpc" not in info
    alone = Path(midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--seed", str(ORACLE_SEED_STRIDE), *s)["artifact"]["path"])
    kept, trained = torch.load(folder / "policy.pt", weights_only=True), torch.load(alone / "policy.pt", weights_only=True)
    assert kept.keys() == trained.keys() and all(torch.equal(kept[k], trained[k]) for k in kept)  # the seed's own training
    assert pd.read_parquet(folder / "curve.parquet").equals(pd.read_parquet(alone / "curve.parquet"))


def test_a_learner_the_planner_cannot_differentiate_leaves_the_planner_out_and_says_why(tmp_path: Path) -> None:
    s = ("--store", str(tmp_path / "store"))
    midle("simulate", "--episodes", "6", "--steps", "6", "--learner", "likelihood", *s)
    midle("fit", "--epochs", "1", *s)
    out = midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--set", "teach.oracle_seeds=2", *s)
    choice = policy_io.read_info(Path(out["artifact"]["path"]))["oracle_choice"]
    assert [c["planner"] for c in choice["candidates"]] == ["ppo", "ppo"]
    assert "teach.mpc.method=adam cannot plan through the likelihood learner" in choice["not_planned"]
