"""Every default constant names where it comes from, and `midle config show` prints it."""

from __future__ import annotations

import dataclasses
import json

import pytest
import tomllib

from midle_cli import provenance
from midle_cli.config import STAGE_CONFIGS
from midle_cli.learners import FAMILIES
from midle_cli.tasks import TASKS, task_class


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_constant_has_exactly_one_known_source(task: str) -> None:
    fields = {f.name for f in dataclasses.fields(task_class(task))}
    table = provenance.TASKS[task]
    assert set(table) == fields, f"missing {fields - set(table)}, stale {set(table) - fields}"
    assert set(table.values()) <= set(provenance.SOURCES)


@pytest.mark.parametrize("stage", list(STAGE_CONFIGS))
def test_every_stage_setting_has_a_source(stage: str) -> None:
    fields = dataclasses.fields(STAGE_CONFIGS[stage])
    assert set(provenance.STAGES[stage]) == {f.name for f in fields}
    assert set(provenance.STAGES[stage].values()) <= set(provenance.SOURCES)
    for table in (f for f in fields if dataclasses.is_dataclass(f.default)):  # a settings table such as teach.mpc
        assert set(provenance.STAGES[f"{stage}.{table.name}"]) == {f.name for f in dataclasses.fields(table.default)}


def test_every_learner_rule_and_constant_has_a_source() -> None:
    for record in FAMILIES.values():
        fields = {f.name for f in dataclasses.fields(record.config)}
        assert set(record.settings) <= fields and set(record.sources) == set(record.settings), record.name
        assert {record.origin, *record.sources.values()} <= set(provenance.SOURCES)
        assert provenance.source("learner", "name", learner=record.name) == record.origin
    for task in TASKS:
        assert set(task_class(task).learners) <= set(FAMILIES)


def test_config_show_lists_a_zoo_familys_own_settings_with_their_sources(cli) -> None:
    out = json.loads(cli("config", "show", "--learner", "kalman", "--json").stdout)
    assert out["learner"] == {"name": "kalman", "eta": 1.0, "noise": 0.125, "prior_std": 0.289, "process_std": 0.0}
    assert out["provenance"]["learner"] == {"name": "our choice", "eta": "our choice", "noise": "our choice", "prior_std": "our choice",
                                            "process_std": "our choice"}


def test_config_show_marks_sources_and_changed_values_and_reads_back(cli, tmp_path) -> None:
    shown = cli("config", "show", "--task", "robot-arm", "--set", "task.R=0.3")
    assert shown.exit_code == 0
    lines = shown.stdout.splitlines()
    assert "B_star = [0.4, 0.4, 0.4]  # paper" in lines
    assert "R = 0.3  # changed; default 0.2 (our choice)" in lines
    assert 'name = "prediction-error"  # authors\' later code' in lines
    saved = tmp_path / "settings.toml"
    saved.write_text(shown.stdout)
    assert tomllib.loads(shown.stdout)["task"]["R"] == 0.3
    again = json.loads(cli("config", "show", "--config", str(saved), "--json").stdout)
    assert again["task"]["R"] == 0.3 and again["simulate"]["task"] == "robot-arm"


def test_config_show_json_carries_the_source_of_every_value(cli) -> None:
    out = json.loads(cli("config", "show", "--stage", "teach", "--json").stdout)
    sources = out.pop("provenance")
    assert {s: set(t) for s, t in sources.items()} == {s: set(t) for s, t in out.items()}
    assert sources["teach"]["timesteps"] == "authors' later code" and sources["task"]["A"] == "paper"
    assert sources["teach"]["mpc"]["horizon"] == "our choice"
    flat = [v for table in sources.values() for v in table.values()]
    assert None not in flat + [v for t in flat if isinstance(t, dict) for v in t.values()]
