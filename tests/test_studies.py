"""The miniature-study builder (tests/studies.py): its TOML reads back with tomllib, and `midle pipeline` loads it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import tomllib
from studies import FULL, TINY, Chain, Inline, Value, render, study_data, study_text, tiny, write_study

from midle_cli import pipeline

EVERY_VALUE: dict[str, Value] = {
    "plain": "lunar-lander",
    "escaped": 'a "quoted" back\\slash, tab\t, newline\n, return\r, feed\f, bell\b, \x01 \x1f \x7f and theta θ',
    "empty": "",
    "integers": [0, -3, 2**62],
    "floats": [0.1, -2.5, 1e-05, 1e16, 1.0, math.inf, -math.inf],
    "booleans": [True, False],
    "nested": [[1, 2], [], ["a", 0.5, True]],
    "path": "/data/examples/csv/mapping.toml",
    "inline": Inline(name="robot-arm", steps=6, x0=[0.1, 0.2], inner=Inline(a=1), none=Inline()),
    "needs quotes": {"a b": 1, "θ": 2, "": 3, "dotted.key": 4},
    "table": {"key": 1, "sub": {"deeper": {"x": "y"}}, "after": [1]},
    "empty table": {},
    "array": [{"name": "a", "fit": {"epochs": 2}}, {"name": "b"}],
    "inline array": [Inline(x=1), Inline()],
}


def test_every_value_type_reads_back_the_same_with_tomllib() -> None:
    assert tomllib.loads(render(EVERY_VALUE)) == EVERY_VALUE


def test_paths_tuples_and_nan_are_written_as_toml_has_them() -> None:
    data = tomllib.loads(render({"path": Path("/a b/c.csv"), "tuple": (1, (2, 3)), "nan": math.nan}))
    assert data["path"] == "/a b/c.csv" and data["tuple"] == [1, [2, 3]] and math.isnan(data["nan"])


def test_tables_inline_tables_and_arrays_of_tables_take_their_toml_forms() -> None:
    teach: dict[str, Value] = {"planner": "mpc", "mpc": {"horizon": 4}}
    chain: dict[str, Value] = {"task": Inline(name="lunar-lander", steps=8), "teach": teach}
    assert render({"top": 1, "chain": [chain]}) == (
        'top = 1\n\n[[chain]]\ntask = { name = "lunar-lander", steps = 8 }\n\n'
        '[chain.teach]\nplanner = "mpc"\n\n[chain.teach.mpc]\nhorizon = 4\n')


def test_a_value_toml_cannot_hold_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="a study value is a string, number, boolean, path, list or table; got None"):
        render({"x": [1, None]})  # type: ignore[list-item]  # on purpose: no TOML value


def test_tiny_gives_fresh_copies_of_the_named_stages_sizes() -> None:
    assert tiny() == TINY and list(tiny()) == list(FULL) and tiny("teach", "ingest") == {"teach": TINY["teach"]}
    settings = tiny("fit")
    settings["fit"]["epochs"] = 9
    assert TINY["fit"] == {"epochs": 1}
    with pytest.raises(ValueError, match="tiny\\(\\) takes stage names .*, got 'fits'"):
        tiny("fits")


def test_set_unset_and_extra_change_one_chain_and_leave_the_other_alone() -> None:
    base = Chain("c", ("simulate", "fit"), task="robot-arm", pool=True, settings=tiny("simulate", "fit"))
    changed = base.set(fit={"epochs": 2, "ensemble": 3}, teach={"timesteps": 64}).unset(simulate=["episodes"])
    assert changed.settings == {"simulate": {}, "fit": {"epochs": 2, "ensemble": 3}, "teach": {"timesteps": 64}}
    assert base.settings == tiny("simulate", "fit")
    with pytest.raises(KeyError, match="ensemble"):
        base.unset(fit=["ensemble"])
    table = Chain("c", ("simulate",), pool=True, extra={"pool": 1, "learners": "x"}).table()
    assert table == {"name": "c", "stages": ["simulate"], "pool": 1, "learners": "x"}
    with pytest.raises(TypeError, match="Chain stages is a sequence of strings, got the string 'simulate'"):
        Chain("c", "simulate")


def test_study_text_reads_back_as_its_data_and_leaves_out_what_is_not_given() -> None:
    chains = [Chain("a", FULL, task={"name": "lunar-lander", "steps": 8}, seed=[0, 1], settings=tiny()),
              Chain("b", ("ingest", "fit"), task="robot-arm", paths=[Path("logs/x.csv")])]
    assert tomllib.loads(study_text(chains, name="s", paper=True)) == study_data(chains, name="s", paper=True)
    b = {"name": "b", "stages": ["ingest", "fit"], "task": "robot-arm", "paths": ["logs/x.csv"]}
    assert tomllib.loads(study_text(chains[1:])) == {"chain": [b]}


def test_the_pipeline_loads_a_study_using_every_chain_key_the_builder_names(tmp_path: Path) -> None:
    lander = Chain("lander", FULL, task={"name": "lunar-lander", "steps": 8},
                   learner={"name": "prediction-error", "eta": 0.2}, seed=[0, 1], baselines=("active-teach", "oracle"),
                   pool=True, rounds=2, rollouts=3, settings=tiny())
    arm = Chain("arm", ("simulate", "fit", "teach"), task="robot-arm", seed=1, baselines=["active-teach"],
                settings={"teach": {"planner": "mpc", "mpc": {"horizon": 4}}})
    logs = Chain("logs", ("ingest", "fit"), task="robot-arm", paths=["logs/a.csv"],
                 settings={"ingest": {"mapping": "mapping.toml", "fps": 5}})
    cron = Chain("cron", ("ingest", "fit"), task="robot-arm", watch_dir=tmp_path / "incoming", init_from="latest")
    conditions: dict[str, Value] = {"conditions": ["active-teaching", "no-teaching"], "participants": 3, "trials": 1}
    users = Chain("users", ("simulate", "report"), task="robot-arm", policies_from=["arm"],
                  settings={"simulate": conditions})
    chains = [lander, arm, logs, cron, users]
    path = write_study(tmp_path / "studies", chains, name="every key", store="store", paper=True, file="s.toml")
    assert path == tmp_path / "studies/s.toml"
    study = pipeline.load(path)
    base = path.resolve().parent
    assert (study.name, study.store, study.paper) == ("every key", base / "store", True)
    assert [c.name for c in study.chains] == ["lander/0", "lander/1", "arm", "logs", "cron", "users"]
    first, second, arm_, logs_, cron_, users_ = study.chains
    assert (first.task, first.task_values) == ("lunar-lander", {"steps": 8})
    assert (first.learner, first.learner_values) == ("prediction-error", {"eta": 0.2})
    assert (first.seed, second.seed, first.pool, first.rounds, first.rollouts) == (0, 1, "lander", 2, 3)
    assert first.baselines == ("active-teach", "oracle") and first.settings == tiny() and first.stages == FULL
    assert arm_.settings == {"teach": {"planner": "mpc", "mpc": {"horizon": 4}}} and arm_.seed == 1
    assert logs_.paths == (base / "logs/a.csv",) and logs_.settings["ingest"]["mapping"] == str(base / "mapping.toml")
    assert (cron_.watch_dir, cron_.init_from) == (tmp_path / "incoming", "latest")
    assert users_.policies_from == ("arm",)
