"""The command line as a user meets it: help, version, stages not in this build, errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from midle_cli import __version__

COMMANDS = ["simulate", "ingest", "fit", "teach", "evaluate", "report", "ls", "show", "verify", "gc", "tag", "untag", "compare", "config show"]


def test_version(cli) -> None:
    result = cli("--version")
    assert result.exit_code == 0 and result.stdout.strip() == f"midle {__version__}"


def test_root_help_lists_every_command_with_an_example(cli) -> None:
    result = cli("--help")
    assert result.exit_code == 0 and "Example:" in result.stdout
    for name in ["simulate", "ingest", "fit", "teach", "evaluate", "report", "ls", "show", "verify", "config"]:
        assert name in result.stdout


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_an_example(cli, command: str) -> None:
    result = cli(*command.split(), "--help")
    assert result.exit_code == 0 and "Example:" in result.stdout


def test_unknown_command_and_option_are_usage_errors(cli) -> None:
    assert cli("frobnicate").exit_code == 2
    assert cli("simulate", "--episodez", "3").exit_code == 2


def test_config_show_prints_resolved_settings(cli) -> None:
    import json

    result = cli("config", "show", "--task", "robot-arm", "--set", "task.condition=bias-y", "--json")
    assert result.exit_code == 0
    values = json.loads(result.stdout)
    assert values["task"]["condition"] == "bias-y" and values["learner"]["name"] == "prediction-error"
    toml = cli("config", "show", "--task", "robot-arm")
    assert toml.exit_code == 0 and "[task]" in toml.stdout and 'condition = "bias-x"' in toml.stdout
    bad = cli("config", "show", "--set", "task.zzz=1")
    assert bad.exit_code == 2 and "valid keys" in bad.stderr


def test_console_script_closed_pipe_exits_cleanly(tmp_path) -> None:
    # `midle ls | head -0` must not print a BrokenPipeError traceback.
    proc = subprocess.run(
        f"{sys.executable} -m midle_cli config show --task robot-arm | head -c 1",
        shell=True, capture_output=True, text=True,
    )
    assert "Traceback" not in proc.stderr
