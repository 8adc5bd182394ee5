"""The recording behind docs/learners.md's measured tables (claims/recorded/zoo/untrained.json) is whole (readme_tables checks the page)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import script

from midle_cli.learners import learner_config
from midle_cli.tasks import task_class

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def zoo():
    """claims/zoo.py as a module (it is a script, not part of the package)."""
    return script(ROOT / "claims" / "zoo.py")


def test_the_recording_holds_every_family_of_both_tasks_at_its_defaults(zoo) -> None:
    recorded = json.loads(zoo.RECORDED.read_text())
    assert (recorded["seeds"], recorded["episodes"]) == (20, 10)
    rows = {(r["task"], r["learner"]): r for r in recorded["families"]}
    for name in zoo.TASKS:
        task = task_class(name)()
        assert {learner for t, learner in rows if t == name} == set(task.learners)
        for learner in task.learners:  # recorded at the constants the code gives now, so a changed default shows here
            assert rows[(name, learner)]["settings"] == learner_config(task, learner).to_json()
    assert {(r["task"], r["eta"]) for r in recorded["likelihood_sweep"]} == {(t, e) for t in zoo.TASKS for e in zoo.LIKELIHOOD_ETAS}


def test_a_recorded_number_is_what_a_fresh_rollout_gives(zoo) -> None:
    """One cell, re-measured: the lander's kalman learner under Passive Learn."""
    recorded = next(r for r in json.loads(zoo.RECORDED.read_text())["families"] if (r["task"], r["learner"]) == ("lunar-lander", "kalman"))
    task = task_class("lunar-lander")()
    again = zoo.measured(task, zoo.job(task, recorded["settings"], "passive-learn"))
    assert again == pytest.approx(recorded["passive-learn"], rel=1e-6, abs=1e-4)
