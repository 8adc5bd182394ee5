"""The task record: one JSON form for every task, rebuilt to the same task, and the lookup of an artifact's task."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from midle_cli.artifacts.task_record import TaskRecord, task_of
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.settings import build_task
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
