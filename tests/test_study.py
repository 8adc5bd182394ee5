"""The simulated user study: participants' streams and priors, trials that carry learning over, and `simulate --condition`."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_json

from midle_cli.artifacts import demos as demos_io
from midle_cli.errors import UsageError
from midle_cli.learners import Learner, LearnerConfig
from midle_cli.rollout import LinearDynamics
from midle_cli.tasks import TaskState
from midle_cli.tasks.robot_arm import RobotArm
from midle_cli.teaching.robots import PassiveRobot
from midle_cli.teaching.study import participant_seeds, simulate_study, stack, study_conditions

ARM = RobotArm(steps=6)
LEARNER = LearnerConfig(name="prediction-error", eta=0.2)
LABELS = ("active-teaching/bias-x", "no-teaching/bias-x", "active-teaching/bias-y", "no-teaching/bias-y")


class Push:
    """A robot that always corrects by +0.1 on x: enough to tell its conditions from Passive Learn's."""

    def act(self, t, state, u_h, theta):
        return torch.zeros_like(u_h).index_fill(1, torch.tensor([0]), 0.1)

    def observe(self, *args) -> None:
        return None

    def belief(self):
        return None


def study(participants: int, trials: int = 2, labels=LABELS):
    conditions = study_conditions(ARM, labels)
    robot_for = lambda cond, theta0: Push() if cond.strategy == "active-teaching" else PassiveRobot()  # noqa: E731
    runs = simulate_study(conditions, LEARNER, participants, trials, 0.5, 7, robot_for, lambda task, e: LinearDynamics(task))
    return conditions, runs


def test_each_trial_starts_from_the_internal_model_the_previous_one_ended_with() -> None:
    conditions, runs = study(3, trials=3)
    lines: list[tuple[int, int, str]] = []
    simulate_study(conditions[:1], LEARNER, 1, 2, 0.5, 0, lambda c, t: PassiveRobot(), lambda task, e: LinearDynamics(task),
                   lambda *a: lines.append(a))
    assert lines == [(1, 2, "trial 1/2 of active-teaching/bias-x"), (2, 2, "trial 2/2 of active-teaching/bias-x")]
    for c, cond in enumerate(conditions):
        mine = [r.trajectory for r in runs if r.condition == c]
        for before, after in zip(mine, mine[1:]):
            # one more learner step from the last recorded frame, by the learner itself, gives the next trial's start
            learner = Learner(cond.task, LEARNER)
            last = TaskState(before.x[:, -1], torch.zeros(3, dtype=torch.int64), before.goal[:, -1])
            ls = learner.update(learner.init(before.theta[:, -1]), last, before.u_h[:, -1], before.u[:, -1], before.x_next[:, -1])
            assert torch.allclose(after.theta[:, 0], ls.theta, atol=1e-12)
    firsts = [r.trajectory.theta[:, 0] for r in runs if r.trial == 0]
    assert all(torch.equal(firsts[0], f) for f in firsts)  # every condition starts from the participant's own prior
    assert len({tuple(t.tolist()) for t in firsts[0]}) == 3  # and the priors differ between participants


def test_adding_participants_leaves_the_others_episodes_unchanged() -> None:
    _, two = study(2)
    _, three = study(3)
    for a, b in zip(two, three):
        for field in ("x", "u_h", "u", "theta"):
            assert torch.equal(getattr(a.trajectory, field), getattr(b.trajectory, field)[:2])
    assert participant_seeds(7, 3) == [7_000_021, 7_000_022, 7_000_023] and participant_seeds(0, 2) == [0, 1]


def test_no_teaching_runs_passive_learn_and_each_condition_its_own_dynamics() -> None:
    conditions, runs = study(2, trials=1)
    assert [c.task.condition for c in conditions] == ["bias-x", "bias-x", "bias-y", "bias-y"]
    for r in runs:
        traj, task = r.trajectory, conditions[r.condition].task
        a = traj.u_r - traj.u_h
        assert torch.equal(a, torch.zeros_like(a)) == (conditions[r.condition].strategy == "no-teaching")
        state = TaskState(traj.x.reshape(-1, 3), torch.zeros(12, dtype=torch.int64), traj.goal.reshape(-1, 3))
        assert torch.allclose(traj.x_next.reshape(-1, 3), task.next_state(state, traj.u.reshape(-1, 3)), atol=1e-12)
    joined, keys = stack(runs)
    assert keys == [(p, c, 0) for p in range(2) for c in range(4)] and joined.x.shape[0] == 8
    assert torch.equal(joined.x[1], runs[1].trajectory.x[0]) and torch.equal(joined.x[4], runs[0].trajectory.x[1])


@pytest.mark.parametrize(("labels", "message"), [
    (("bias-x",), "--condition 'bias-x' names no single robot strategy (expected one of no-teaching, active-teaching); "
                  "fix: e.g. --condition active-teaching/bias-x"),
    (("active-teaching/bias-z",), "dynamics 'bias-z' is not a condition of task robot-arm (expected bias-x, bias-y)"),
    (("no-teaching", "passive/"), "--condition lists a condition twice"),
])
def test_bad_conditions_are_usage_errors_naming_them(labels, message) -> None:
    with pytest.raises(UsageError, match=re.escape(message)):
        study_conditions(ARM, labels)


SMALL_TEACH = ("--timesteps", "256", "--n-envs", "8", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64")


@pytest.fixture(scope="module")
def taught(tmp_path_factory) -> tuple[Path, str]:
    """A store with an arm (bias-x) model and its Active Teach policy, both tiny."""
    store = tmp_path_factory.mktemp("study") / "store"
    s = ("--store", str(store))
    run_json("simulate", "--task", "robot-arm", "--episodes", "6", "--steps", "8", *s)
    run_json("fit", "--epochs", "1", "--set", "fit.response_episodes=0", *s)
    return store, run_json("teach", "--baseline", "active-teach", *SMALL_TEACH, *s)["artifact"]["id"]


def test_a_simulated_user_study_goes_through_report_with_h6_computed(taught) -> None:
    store, policy = taught
    s = ("--store", str(store))
    out = run_json("simulate", "--policy", policy, "--condition", "active-teaching/bias-x", "--condition", "no-teaching/bias-x",
                   "--participants", "4", "--trials", "2", "--steps", "8", *s)
    assert out["episodes"] == 16 and out["participants"] == 4 and out["trials"] == 2 and out["policy"] == policy
    data = demos_io.read(Path(out["artifact"]["path"]))
    e = data.episodes
    assert e["participant"] == [f"p0{p}" for p in range(1, 5) for _ in range(4)] and e["trial"] == [1, 2] * 8
    assert e["condition"] == (["active-teaching/bias-x"] * 2 + ["no-teaching/bias-x"] * 2) * 4
    assert e["policy"] == ([policy] * 2 + ["passive-learn"] * 2) * 4 and e["seed"] == [p for p in range(4) for _ in range(4)]
    a = (np.asarray(data.frames["assist.action"]) - np.asarray(data.frames["action"])).reshape(16, 8, 3)
    passive = np.array(["no-teaching" in c for c in e["condition"]])
    assert np.abs(a[passive]).max() == 0 and np.abs(a[~passive]).max() > 0  # the policy corrects; Passive Learn does not
    stats = run_json("report", "--demos", out["artifact"]["id"], "--format", "json", *s)  # --json prints stats.json
    rm = stats["user_study"]["repeated_measures"]
    assert stats["user_study"]["status"] == "analysed" and rm["n_participants"] == 4 and rm["random_effects"] == ["participant"]
    h6 = next(h for h in stats["hypotheses"] if h["id"] == "H6")
    assert h6["verdict"] in ("supported", "not supported") and h6["tests"][0]["statistic"] == rm["terms"][2]["F"]
    assert 0 <= h6["p_value"] <= 1 and h6["p_value"] == rm["terms"][2]["p_value"]
    again = run_json("simulate", "--policy", policy, "--condition", "active-teaching/bias-x", "--condition", "no-teaching/bias-x",
                     "--participants", "4", "--trials", "2", "--steps", "8", *s)
    assert again["up_to_date"]


def test_a_condition_without_a_policy_for_its_dynamics_is_exit_2_naming_it(cli, taught) -> None:
    store, policy = taught
    result = cli("simulate", "--policy", policy, "--condition", "active-teaching/bias-y", "--condition", "no-teaching/bias-y",
                 "--participants", "2", "--steps", "8", "--store", str(store))
    assert result.exit_code == 2, result.stderr
    assert (f"--condition 'active-teaching/bias-y' needs exactly one --policy trained for dynamics 'bias-y', found 0 among the "
            f"policies given: {policy} (bias-x)") in result.stderr
    alone = cli("simulate", "--task", "robot-arm", "--participants", "3", "--steps", "8", "--store", str(store))
    assert alone.exit_code == 2 and "--participants and --trials set up a user study, which needs its conditions" in alone.stderr


def test_the_example_design_file_resolves_to_the_2x2_study_of_20_participants() -> None:
    from midle_cli.settings import Layers
    from midle_cli.stages import simulate

    example = Path(__file__).resolve().parents[1] / "data/examples/user_study.toml"
    cfg = simulate.resolve_settings(Layers({"simulate.task": "robot-arm"}, (), example)).stage
    assert cfg.conditions == LABELS and cfg.participants == 20 and cfg.trials == 3
    assert [(c.strategy, c.task.condition) for c in study_conditions(ARM, cfg.conditions)] == [
        ("active-teaching", "bias-x"), ("no-teaching", "bias-x"), ("active-teaching", "bias-y"), ("no-teaching", "bias-y")]
