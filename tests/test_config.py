"""Settings precedence (default < file < env < --set < flag), coercion and errors."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from midle_cli.config import resolve
from midle_cli.config_toml import render_toml
from midle_cli.errors import UsageError
from midle_cli.settings import parse_set


def test_precedence_of_every_layer(tmp_path: Path) -> None:
    cfg = tmp_path / "study.toml"
    cfg.write_text("[simulate]\nepisodes = 11\nseed = 1\nalpha = 0.3\n[task]\nbeta = 9.0\n")
    env = {"MIDLE_SIMULATE__SEED": "2", "MIDLE_SIMULATE__ALPHA": "0.4"}
    r = resolve("simulate", flags={"simulate.alpha": 0.6}, sets=["simulate.alpha=0.5", "task.beta=8"], config_file=cfg, env=env)
    assert r.stage.episodes == 11  # file
    assert r.stage.seed == 2  # env beats file
    assert r.task.beta == 8.0  # --set beats file
    assert r.stage.alpha == 0.6  # flag beats --set, env and file


def test_defaults_and_task_learner_defaults() -> None:
    r = resolve("simulate", env={})
    assert (r.stage.task, r.stage.episodes, r.stage.alpha) == ("lunar-lander", 50, 0.5)
    assert r.learner is not None and r.learner.name == "prediction-error"
    r = resolve("simulate", flags={"simulate.task": "goal-influence"}, env={})
    assert r.learner is not None and r.learner.name == "bayes"


def test_set_values_are_json_and_lists_become_tuples() -> None:
    assert parse_set(["task.B_star=[0.0, 0.8]", "task.condition=bias-y"]) == {"task.B_star": [0.0, 0.8], "task.condition": "bias-y"}
    r = resolve("simulate", sets=["task.B_star=[0.0,0.8]"], env={})
    assert r.task.B_star == (0.0, 0.8) and r.task.theta_star == (0.8,)


@pytest.mark.parametrize(
    "sets, message",
    [
        (["task.nope=1"], r"unknown setting 'task.nope'; valid keys: task.steps, task.dt, task.beta"),
        (["simulate.episodes=0"], r"simulate.episodes must be >= 1, got 0"),
        (["simulate.alpha=1.5"], r"simulate.alpha must be in \[0, 1\], got 1.5"),
        (["task.beta=abc"], r'task.beta: expected a number, got "abc"'),
        (["task.dt=Infinity"], r"task.dt: expected a finite number, got Infinity"),
        (["task.A=[[1.0,NaN],[0.0,1.0]]"], r"task.A: expected a finite number, got NaN"),
        (["task.A=[1,2]"], r"task.A: expected a list"),
        (["banana.x=1"], r"unknown section 'banana'"),
        (["episodes=3"], r"must be SECTION.KEY"),
        (["task.beta"], r"--set expects KEY=VALUE"),
        (["learner.name=bayes"], r"learner 'bayes' does not apply to task lunar-lander"),
        (["learner.eta=-1"], r"learner.eta must be > 0"),
        (["learner.rule=junk"], r"learner.rule must be one of prediction-error, likelihood, got 'junk' \(only the threshold"),
        (["simulate.seed=-1"], r"simulate.seed must be in 0..9223372036854775807 .*got -1; fix: --seed 0"),
        (["simulate.seed=18446744073709551616"], r"simulate.seed must be in 0..9223372036854775807 .*got 18446744073709551616"),
        (["task.R=0"], r"lunar-lander: task.R must be > 0 \(every entry\), got 0.0; fix: e.g. --set task.R=0.5"),
        (["task.Q=[-1,1]"], r"lunar-lander: task.Q must be >= 0 \(every entry\), got \[-1.0,1.0\]; fix: e.g. --set task.Q=\[1.0,1.0\]"),
        (["task.B_star=[0.1,0.2,0.3]"], r"task.B_star needs 2 values, got \[0.1,0.2,0.3\]; fix: e.g. --set task.B_star=\[0.0,0.5\]"),
        (["simulate.task=robot-arm", "task.theta_low=[0,0.05,-0.5,-0.5]"], r"task.theta_low must keep B_xx and B_yy > 0"),
        (["simulate.task=robot-arm", "task.B_star=[0.4,-0.1,0.4]"], r"robot-arm: task.B_star must be > 0 \(every entry\)"),
        (["simulate.task=goal-influence", "task.empty_tray=5"], r"task.empty_tray is a tray index 0..2, got 5"),
        (["simulate.task=preference-influence", "task.theta_low=[0.0,0.1,0.1]"], r"task.theta_low must be > 0"),
    ],
)
def test_bad_settings_are_usage_errors(sets: list[str], message: str) -> None:
    with pytest.raises(UsageError, match=message):
        resolve("simulate", sets=sets, env={})


@pytest.mark.parametrize(
    "stage, sets, message",
    [
        ("teach", ["teach.batch_size=1"], r"teach.batch_size must be >= 2 \(PPO normalises advantages"),
        ("teach", ["teach.net_arch=[64,0]"], r"teach.net_arch widths must be >= 1, got \[64, 0\]"),
        ("junk", [], r"unknown stage 'junk'; valid stages: simulate, ingest, fit"),
    ],
)
def test_bad_stage_settings_are_usage_errors(stage: str, sets: list[str], message: str) -> None:
    with pytest.raises(UsageError, match=message):
        resolve(stage, sets=sets, env={}, uses_learner=False)


@pytest.mark.parametrize("stage", ["fit", "teach", "evaluate"])
def test_stages_whose_task_comes_from_their_input_resolve_without_one(stage: str) -> None:
    assert resolve(stage, env={}, uses_learner=False).task.name == "lunar-lander"
    assert resolve(stage, flags={f"{stage}.task": "robot-arm"}, env={}, uses_learner=False).task.name == "robot-arm"


def test_a_free_length_constant_takes_any_number_of_entries() -> None:
    r = resolve("simulate", sets=["simulate.task=preference-influence", "task.bayes_grid=[0.2,0.5,1.0,2.0]"], env={})
    assert r.task.bayes_grid == (0.2, 0.5, 1.0, 2.0)


def test_unknown_environment_key_is_an_error() -> None:
    with pytest.raises(UsageError, match=r"unknown setting 'simulate.episode'"):
        resolve("simulate", env={"MIDLE_SIMULATE__EPISODE": "3"})


@pytest.mark.parametrize(("name", "meant"), [("MIDLE_SIMULATE_EPISODES", "MIDLE_SIMULATE__EPISODES"),
                                             ("MIDLE_TASK_STEPS", "MIDLE_TASK__STEPS"), ("MIDLE_FIT_EPOCHS", "MIDLE_FIT__EPOCHS")])
def test_a_setting_variable_with_one_underscore_is_an_error_naming_the_right_name(name: str, meant: str) -> None:
    with pytest.raises(UsageError, match=rf"^environment variable {name} is not read: a setting's "
                                         rf"variable puts two underscores between section and key; fix: rename it {meant}$"):
        resolve("simulate", env={name: "3"})
    # the variables midle reads by their own names, and others' variables, stay unread and allowed
    assert resolve("simulate", env={"MIDLE_STORE": "s", "MIDLE_DEBUG": "1", "MIDLE_TEST_G1": "x", "MIDLE_SIMULATE": "1"}).stage.episodes == 50


def test_config_file_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[simulate\nepisodes = 3\n")
    with pytest.raises(UsageError, match=r"bad.toml is not valid TOML"):
        resolve("simulate", config_file=bad, env={})
    with pytest.raises(UsageError, match=r"does not exist"):
        resolve("simulate", config_file=tmp_path / "missing.toml", env={})
    flat = tmp_path / "flat.toml"
    flat.write_text("episodes = 3\n")
    with pytest.raises(UsageError, match=r"'episodes' must be a \[table\]"):
        resolve("simulate", config_file=flat, env={})


def test_a_toml_date_where_a_setting_expects_another_type_is_a_usage_error(tmp_path: Path) -> None:
    cfg = tmp_path / "dated.toml"
    cfg.write_text("[simulate]\nseed = 1979-05-27\n")
    with pytest.raises(UsageError, match=r'simulate.seed: expected an integer, got "1979-05-27"'):
        resolve("simulate", config_file=cfg, env={})
    cfg.write_text("[learner]\nname = 1979-05-27T07:32:00\n")
    with pytest.raises(UsageError, match=r'learner.name: expected a string, got "1979-05-27 07:32:00"'):
        resolve("simulate", config_file=cfg, env={})


def test_rendered_toml_reads_back_to_the_same_config(tmp_path: Path) -> None:
    r = resolve("simulate", flags={"simulate.task": "robot-arm"}, sets=["task.condition=bias-y"], env={})
    path = tmp_path / "round.toml"
    path.write_text(render_toml(r.as_dict("simulate")))
    assert resolve("simulate", config_file=path, env={}).as_dict("simulate") == r.as_dict("simulate")


def test_report_formats_in_any_order_or_repeated_name_the_same_report() -> None:
    one = resolve("report", sets=['report.formats=["html","md","md"]'], env={}, uses_learner=False)
    two = resolve("report", sets=['report.formats=["md","html"]'], env={}, uses_learner=False)
    assert one.stage.formats == two.stage.formats == ("md", "html")
    assert one.as_dict("report") == two.as_dict("report")


@pytest.mark.parametrize(
    "stage, sets, message",
    [
        ("fit", ["fit.seed=-1"], r"fit.seed must be in 0..9223372036854775807, got -1"),
        ("fit", ["fit.seed=99999999999999999999"], r"fit.seed must be in 0..9223372036854775807"),
        ("teach", ["teach.seed=4294967295"], r"teach.seed must be in 0..4294967232, got 4294967295"),
        ("evaluate", ["evaluate.seed=9223372036854775807"], r"evaluate.seed must be in 0..9223372036850775750"),
    ],
)
def test_seeds_outside_what_each_stage_can_draw_from_are_usage_errors(stage: str, sets: list[str], message: str) -> None:
    with pytest.raises(UsageError, match=message):
        resolve(stage, sets=sets, env={}, uses_learner=False)


@pytest.mark.parametrize("dt", ["0", "1e-300", "1e300"])
def test_a_control_step_outside_what_float32_timestamps_hold_is_a_usage_error(dt: str) -> None:
    with pytest.raises(UsageError, match=r"task.dt \(the control step, s\) must be in \[0.0001, 3600.0\]"):
        resolve("simulate", sets=[f"task.dt={dt}"], env={})


def test_config_show_of_a_stage_without_a_task_setting_refuses_task(cli) -> None:
    result = cli("config", "show", "--stage", "report", "--task", "robot-arm")
    assert result.exit_code == 2 and "--task does not apply to --stage report" in result.stderr


def test_an_unknown_key_in_another_stages_section_fails_in_every_stage(tmp_path: Path) -> None:
    config = tmp_path / "c.toml"
    config.write_text("[simulate]\nepisodes = 5\n[fit]\nepoch = 3\n")
    with pytest.raises(UsageError, match=r"unknown setting 'fit.epoch'; valid keys: fit.task"):
        resolve("simulate", config_file=config, env={})
    with pytest.raises(UsageError, match=r"^environment \(MIDLE_\* variables\): unknown setting 'teach.steps'"):
        resolve("simulate", env={"MIDLE_TEACH__STEPS": "3"})
    with pytest.raises(UsageError, match=rf"^config file {re.escape(str(config))}: unknown setting 'fit.epoch'"):
        resolve("simulate", config_file=config, env={})
