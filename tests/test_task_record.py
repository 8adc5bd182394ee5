"""The task record: one JSON form for every task, rebuilt to the same task, and the lookup of an artifact's task."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from midle_cli.artifacts.recorded_task import task_of
from midle_cli.artifacts.task_record import EPISODE, SHAPE, TaskRecord, check_same_task, digest
from midle_cli.coercion import build_task
from midle_cli.errors import ArtifactError, InvalidInputError, UsageError
from midle_cli.tasks import TASKS


@pytest.mark.parametrize("name", sorted(TASKS))
def test_the_json_form_rebuilds_the_same_task(name: str) -> None:
    task = TASKS[name]()
    data = json.loads(json.dumps(TaskRecord.of(task).to_json()))  # through JSON text: tuples come back as lists
    assert list(data)[0] == "name" and list(data)[-2:] == ["n", "m"]
    assert (data["n"], data["m"]) == (task.n, task.m)
    assert set(data) - {"name", "n", "m"} == {f.name for f in dataclasses.fields(task)}
    assert TaskRecord.from_json(data, "probe").build() == task


def test_changed_constants_survive_and_overrides_apply_on_top() -> None:
    task = build_task("robot-arm", {"condition": "bias-y", "steps": 7})
    record = TaskRecord.from_json(json.loads(json.dumps(TaskRecord.of(task).to_json())), "probe")
    assert record.build().condition == "bias-y" and record.build().steps == 7
    rebuilt = record.build({"steps": 9})
    assert (rebuilt.condition, rebuilt.steps) == ("bias-y", 9)


def test_settings_form_has_no_sizes() -> None:
    task = TASKS["lunar-lander"]()
    settings = TaskRecord.of(task).settings()
    assert settings == {"name": "lunar-lander", **dataclasses.asdict(task)}


def test_a_record_without_a_name_is_an_artifact_error() -> None:
    with pytest.raises(ArtifactError, match=r"model abc: the recorded task has no name \(expected a 'name' string, got None\)"):
        TaskRecord.from_json({"steps": 3}, "model abc")


def test_a_bad_recorded_constant_is_a_usage_error_naming_it() -> None:
    with pytest.raises(UsageError, match=r"task\.steps: expected an integer, got \"x\""):
        TaskRecord.from_json({"name": "lunar-lander", "steps": "x"}, "probe").build()


def test_task_of_reads_each_kind_from_its_own_file(tmp_path: Path) -> None:
    block = TaskRecord.of(build_task("robot-arm", {"steps": 5})).to_json()
    files = {"model": ("model.json", {"task": block}), "policy": ("policy.json", {"task": block, "policy_type": "mpc"}),
             "evaluation": ("info.json", {"task": block}),
             "demos": ("meta/info.json", {"codebase_version": "v3.0", "midle": {"task": block}})}
    for kind, (rel, content) in files.items():
        folder = tmp_path / kind
        (folder / rel).parent.mkdir(parents=True)
        (folder / rel).write_text(json.dumps(content))
        assert task_of(kind, folder).build().steps == 5, kind
    with pytest.raises(ArtifactError, match="a report artifact records no task"):
        task_of("report", tmp_path)


# ---- identity: a task is its constants, compared wherever inputs meet ---------------------------------------------------
@pytest.mark.parametrize("name", sorted(TASKS))
def test_episode_constants_leave_the_digest_and_every_other_constant_moves_it(name: str) -> None:
    task = TASKS[name]()
    for field in dataclasses.fields(task):
        value = getattr(task, field.name)
        changed = _changed(value)
        if changed is None:
            continue
        try:
            other = build_task(name, {field.name: changed})
        except UsageError:  # a value this constant may not take (a shape, a bound): nothing to compare
            continue
        moved = digest(other) != digest(task)
        assert moved == (field.name not in EPISODE and not field.name.startswith("demo_")), field.name


def _changed(value: object) -> object:
    """A slightly different value of a constant (None where none is at hand)."""
    if isinstance(value, bool) or isinstance(value, str):
        return None
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 1.01 + 0.001
    if isinstance(value, tuple) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return [value[0] * 1.01 + 0.001, *value[1:]]
    if isinstance(value, tuple) and value and all(isinstance(r, tuple) and r for r in value):
        return [[value[0][0] * 1.01 + 0.001, *value[0][1:]], *[list(r) for r in value[1:]]]
    return None


def test_a_mismatch_is_exit_3_naming_the_first_constant_that_differs() -> None:
    task = TASKS["lunar-lander"]()
    check_same_task(task, TaskRecord.of(task.replace(steps=9, B_0=(0.0, 0.8))), "policy p")  # an episode apart: the same task
    with pytest.raises(InvalidInputError, match=r"^policy p was made for another task: its task.Q is \[0.0, 1.0\], this run's is "
                                                r"\[1.0, 1.0\] \(task digests [0-9a-f]{16} and [0-9a-f]{16}\); fix: give policy artifacts"):
        check_same_task(task, TaskRecord.of(task.replace(Q=(0.0, 1.0))), "policy p")
    arm = TASKS["robot-arm"]()
    with pytest.raises(InvalidInputError, match=r"its task is \"robot-arm\", this run's is \"lunar-lander\""):
        check_same_task(task, arm, "model m")
    assert EPISODE.isdisjoint(SHAPE)


def test_sizes_come_first_and_a_shape_check_ignores_the_dynamics() -> None:
    arm3 = build_task("linear", {})
    arm2 = build_task("linear", {"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[0.4, 0.0], [0.0, 0.4]], "w": [-0.15, 0.0],
                                 "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[0.2, 0.0], [0.0, 0.2]], "goals": [[0.5, 0.0]],
                                 "demo_centre": [0.5, 0.0], "demo_spread": [0.3, 0.3], "start": [0.5, 0.0], "start_spread": [0.0, 0.0],
                                 "state_names": ["x", "y"], "state_units": ["m", "m"], "command_names": ["a", "b"],
                                 "command_units": ["m/s", "m/s"]})
    with pytest.raises(InvalidInputError, match=r"its state size n is 2, this run's is 3"):
        check_same_task(arm3, TaskRecord.of(arm2), "model m")
    other_b = arm3.replace(B=((0.5, 0.0, 0.0), (0.0, 0.4, 0.0), (0.0, 0.0, 0.4)))
    check_same_task(arm3, TaskRecord.of(other_b), "model m", shape_only=True)  # a fine-tune may follow other dynamics
    with pytest.raises(InvalidInputError, match=r"its task.B is \[\[0.5"):
        check_same_task(arm3, TaskRecord.of(other_b), "model m")
    with pytest.raises(InvalidInputError, match=r"its theta high is \[2.0, 1.5, 0.5, 0.5\]"):
        check_same_task(arm3, TaskRecord.of(arm3.replace(theta_high=(2.0, 1.5, 0.5, 0.5))), "model m", shape_only=True)


def test_a_record_written_before_a_constant_existed_compares_as_its_default() -> None:
    task = TASKS["robot-arm"]()
    old = {k: v for k, v in TaskRecord.of(task).to_json().items() if k != "demo_gain" and k != "goal_tolerance"}
    check_same_task(task, TaskRecord.from_json(json.loads(json.dumps(old)), "old"), "model old")
    assert digest(TaskRecord.from_json(old, "old").build()) == digest(task)
    broken = {**TaskRecord.of(task).to_json(), "bogus": 1}
    with pytest.raises(ArtifactError, match=r"model old: its recorded task does not build"):
        check_same_task(task, TaskRecord.from_json(broken, "old"), "model old")
