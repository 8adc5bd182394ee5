"""The contract every family of the learner zoo keeps, on every task that lists it.

Batch equals per-episode, theta stays in the task's bounds, a step without information does what
the family's record says, the JSON form round-trips, the defaults validate, the state operations
(repeat, with_theta) agree with the step, and the record's ``differentiable`` is true to the step.
"""

from __future__ import annotations

import json

import pytest
import torch

from midle_cli.draws import Draws
from midle_cli.learners import FAMILIES, Learner, LearnerConfig, LearnerState, family, learner_config
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import TASKS, Task, TaskState

f64 = torch.float64
CASES = [(t, name) for t in TASKS for name in TASKS[t]().learners]
"""(task, learner) for every learner every built-in task (and the linear task's default file) lists."""


def case_id(case: tuple[str, str]) -> str:
    return f"{case[0]}-{case[1]}"


def setup(task_name: str, name: str, episodes: int = 3, seed: int = 5) -> tuple[Task, Learner, TaskState, LearnerState]:
    """The task, its learner at the task's defaults, demo start states and the learners' start."""
    task = TASKS[task_name]()
    learner = Learner(task, learner_config(task, name))
    state, theta0 = task.initial(episodes, Draws.per_row(range(seed, seed + episodes)), demo=True)
    return task, learner, state, learner.init(theta0)


def one_step(task: Task, learner: Learner, state: TaskState, ls: LearnerState, seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """The humans' commands and executed commands under a random correction of the task's full bound."""
    u_h = learner.act(ls, state, Draws.shared(seed))
    a = task.action_bound * (2 * torch.rand(u_h.shape, generator=torch.Generator().manual_seed(seed + 1), dtype=f64) - 1)
    return u_h, u_h + 0.5 * a


def test_every_family_is_listed_by_a_task_and_every_listed_learner_is_a_family() -> None:
    listed = {name for _, name in CASES}
    assert listed == set(FAMILIES)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_defaults_validate_and_the_json_form_round_trips(case: tuple[str, str]) -> None:
    task_name, name = case
    task = TASKS[task_name]()
    cfg = learner_config(task, name)
    cfg.validate(task)
    stored = json.loads(json.dumps(cfg.to_json()))
    again = LearnerConfig.from_json(stored)
    assert again == cfg and type(again) is type(cfg) is family(name).config
    record = family(name)
    assert set(stored) == {"name", *record.settings} - ({"step_scale"} if not cfg.step_scale else set())
    assert set(record.sources) == set(record.settings)  # every setting names its source (`midle config show`)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_a_batch_steps_as_each_episode_would_alone(case: tuple[str, str]) -> None:
    task_name, name = case
    task = TASKS[task_name]()
    steps = min(task.steps, 5)
    seeds = [11, 12, 13]

    def run(rows: list[int]) -> torch.Tensor:
        learner = Learner(task, learner_config(task, name))
        state, theta0 = task.initial(len(rows), Draws.per_row(rows), demo=True)
        robot = RandomCorrection(task, task.action_bound, Draws.per_row([r + 100 for r in rows]))
        return rollout(task, learner, robot, state, theta0, steps, 0.5, Draws.per_row([r + 200 for r in rows])).theta_next

    batch = run(seeds)
    alone = torch.cat([run([s]) for s in seeds])
    assert torch.allclose(batch, alone, rtol=1e-10, atol=1e-12)
    assert (batch[:, -1] != batch[:, 0]).any()  # the learners learnt something the comparison can see


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_theta_stays_in_the_tasks_bounds(case: tuple[str, str]) -> None:
    task_name, name = case
    task = TASKS[task_name]()
    learner = Learner(task, learner_config(task, name))
    state, theta0 = task.initial(8, Draws.shared(0), demo=True)
    robot = RandomCorrection(task, 2 * task.action_bound, Draws.shared(1))  # corrections up to the bound, often pinned there
    theta = rollout(task, learner, robot, state, theta0, min(task.steps, 20), 0.5, Draws.shared(2)).theta_next
    if family(name).theta_set:  # theta is the posterior mean over the task's set: inside the set's box (which may pass the bounds)
        low, high = task.theta_set().min(0).values, task.theta_set().max(0).values
    else:
        low, high = torch.tensor(task.layout.low, dtype=f64), torch.tensor(task.layout.high, dtype=f64)
        assert torch.allclose(task.layout.project(theta), theta, atol=1e-12)
    assert ((theta >= low - 1e-12) & (theta <= high + 1e-12)).all()


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_a_step_without_information_leaves_theta_where_the_family_says(case: tuple[str, str]) -> None:
    task, learner, state, ls = setup(*case)
    u_h, u = one_step(task, learner, state, ls)
    x_next = task.step(state, u).x
    new = learner.update(ls, state, u_h, u, x_next)
    if learner.reads_next_state:
        expected = task.predict(ls.theta, state, u_h)  # x' exactly as the human predicted, though the robot intervened
        quiet = learner.update(ls, state, u_h, u, expected)
        assert torch.allclose(quiet.theta, learner.resting(ls), rtol=1e-12, atol=1e-14)
        assert not torch.allclose(new.theta, quiet.theta)  # and an informative x' does move it
    else:  # the step reads the commands alone: x' changes nothing
        moved = learner.update(ls, state, u_h, u, x_next + 0.1)
        assert torch.equal(moved.theta, new.theta)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_repeat_and_with_theta_agree_with_the_step(case: tuple[str, str]) -> None:
    task, learner, state, ls = setup(*case)
    u_h, u = one_step(task, learner, state, ls)
    x_next = task.step(state, u).x
    ls = learner.update(ls, state, u_h, u, x_next)  # a state some way into the episode
    k = 3
    rep = learner.repeat(ls, k)
    assert rep.theta.shape[0] == 3 * k and torch.equal(rep.theta[:k], ls.theta[:1].expand(k, -1))
    twice = TaskState(*(v.repeat_interleave(k, 0) for v in state))
    stepped = learner.update(rep, twice, u_h.repeat_interleave(k, 0), u.repeat_interleave(k, 0), x_next.repeat_interleave(k, 0))
    alone = learner.repeat(learner.update(ls, state, u_h, u, x_next), k)
    assert torch.allclose(stepped.theta, alone.theta, rtol=1e-12, atol=1e-14)
    truth = task.layout.project(ls.theta + 0.01)
    set_ = learner.with_theta(ls, truth)
    if family(case[1]).theta_set:  # theta is the belief's mean: the belief holds it already
        assert set_ is ls and learner.mixture(ls) is not None
        thetas, log_w = learner.mixture(ls)
        assert torch.allclose(log_w.exp().sum(-1), torch.ones(3, dtype=f64)) and torch.allclose(log_w.exp() @ thetas, ls.theta)
    else:
        assert torch.equal(set_.theta, truth) and set_.aux is ls.aux and learner.mixture(ls) is None


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_the_records_differentiable_is_true_to_the_step(case: tuple[str, str]) -> None:
    """Where the record says differentiable, autograd's d theta_{t+1} / d a matches central differences; sign's is zero."""
    task, learner, state, ls = setup(*case)
    u_h, u = one_step(task, learner, state, ls)
    a0 = (u - u_h) / 0.5

    def next_theta(a: torch.Tensor) -> torch.Tensor:
        executed = u_h + 0.5 * a
        return learner.update(ls, state, u_h, executed, task.step(state, executed).x).theta.sum()

    if not learner.differentiable and learner.reads_next_state is False:
        pytest.skip("the step differentiates the DARE: its derivative in a would need the DARE's second derivative")
    a = a0.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(next_theta(a), a, allow_unused=True)
    grad = torch.zeros_like(a0) if grad is None else grad
    h = 1e-6
    numeric = torch.zeros_like(a0)
    for e in range(a0.shape[0]):
        for j in range(a0.shape[1]):
            d = torch.zeros_like(a0)
            d[e, j] = h
            numeric[e, j] = (next_theta(a0 + d) - next_theta(a0 - d)) / (2 * h)
    if learner.differentiable:
        assert torch.allclose(grad, numeric, rtol=1e-4, atol=1e-6)
        assert numeric.abs().max() > 0 or not learner.reads_next_state
    else:  # piecewise constant: autograd and differences both see no slope, which is why a planner samples (cem)
        assert torch.equal(grad, torch.zeros_like(grad)) and torch.allclose(numeric, torch.zeros_like(numeric))
