"""docs/real-data.md's quickstart, run command by command from the page as a user would type it, with what each prints."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
import tomllib
from typer.testing import CliRunner

from midle_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]


def quickstart() -> list[list[str]]:
    text = (ROOT / "docs/real-data.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- real-data-quickstart -->\n```sh\n(.*?)```\n<!-- /real-data-quickstart -->", text, re.S)
    assert block is not None, "docs/real-data.md has no real-data-quickstart block"
    return [shlex.split(line) for line in block.group(1).splitlines() if line.strip()]


@pytest.mark.slow  # a whole fit or study: minutes on a busy machine; `make test-slow`
def test_the_quickstart_runs_and_prints_the_trust_verdict(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").symlink_to(ROOT / "data")  # the page's paths are relative to a checkout
    env = {"MIDLE_STORE": str(tmp_path / "store")}
    commands = quickstart()
    assert [c[:2] for c in commands] == [["midle", "ingest"], ["midle", "ingest"], ["midle", "task"], ["midle", "ingest"],
                                         ["midle", "fit"], ["midle", "predict"], ["midle", "ls"], ["midle", "report"]]
    assert commands[4][-2:] == ["--epochs", "10"]
    commands[4][-1] = "2"  # the page's path, not the quality of its fit, is under test
    printed = []
    for command in commands:
        target = None
        if ">" in command:  # a redirect of what the command prints into a file
            at = command.index(">")
            command, target = command[:at], command[at + 1]
        result = CliRunner().invoke(app, command[1:], env=env, catch_exceptions=False)
        assert result.exit_code == 0, (command, result.stderr)
        if target:
            (tmp_path / target).write_text(result.stdout)
        printed.append(result.stdout)
    template = tomllib.loads((tmp_path / "mapping.toml").read_text())
    assert template["source"]["participant"] == "participant"  # the log's own operator column, found by the template
    assert "warning: off-diagonal" not in printed[2] and (tmp_path / "robot.toml").is_file()
    for fitted in (printed[4], printed[5]):  # fit and predict print the verdict on theta^, with its first fix
        verdict = re.search(r"^  trust: (.*)$", fitted, re.M)
        assert verdict is not None, fitted
        assert verdict.group(1).startswith("do not trust theta^: 4 episodes") and "first fix (episodes)" in verdict.group(1)
    assert "do not trust (episodes)" in printed[6]  # midle ls
    assert "None" not in printed[4] and "theta_error -" in printed[5]  # rounded, '-' for what is not known
    report = json.loads((tmp_path / "store/report" / next(p.name for p in (tmp_path / "store/report").iterdir() if p.name != "latest")
                         / "stats.json").read_text())
    assert report["participants"]["trust"]["first_fix"] == "episodes"
    markdown = (next(p for p in (tmp_path / "store/report").iterdir() if p.name != "latest") / "report.md").read_text()
    assert markdown.index("Can θ^ be trusted?") < markdown.index("θ^_t per participant") < markdown.index("Hypotheses")
