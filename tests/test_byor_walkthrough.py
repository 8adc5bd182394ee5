"""docs/your-robot.md's "Bring your own robot" walk-through, run command by command as a user would type it."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pyarrow.parquet as pq
from typer.testing import CliRunner

from midle_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]


def walkthrough() -> list[list[str]]:
    text = (ROOT / "docs" / "your-robot.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- byor-walkthrough -->\n```sh\n(.*?)```\n<!-- /byor-walkthrough -->", text, re.S)
    assert block is not None, "docs/your-robot.md has no byor-walkthrough block"
    return [shlex.split(line) for line in block.group(1).splitlines() if line.strip()]


def test_the_walkthrough_goes_from_a_csv_log_to_theta_hat_per_participant(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").symlink_to(ROOT / "data")  # the walk-through's paths are relative to a checkout
    env = {"MIDLE_STORE": str(tmp_path / "store")}
    commands = walkthrough()
    assert [c[:2] for c in commands] == [["midle", "ingest"], ["midle", "task"], ["midle", "ingest"], ["midle", "fit"],
                                         ["midle", "predict"], ["midle", "report"]]
    # the walk-through's path, not the quality of its fit, is under test: the fit runs 2 of the page's 10 epochs
    assert commands[3][-2:] == ["--epochs", "10"]
    commands[3][-1] = "2"
    outputs = []
    for command in commands:
        result = CliRunner().invoke(app, [*command[1:], "--json"], env=env, catch_exceptions=False)
        assert result.exit_code == 0, (command, result.stderr)
        outputs.append(json.loads(result.stdout))
    assert outputs[0]["task"] == "robot-arm" and len(outputs[1]["B"]) == 3 and len(outputs[1]["B"][0]) == 3
    assert outputs[2]["task"] == "linear" and not [w for w in outputs[2]["warnings"] if "not task" in w]
    predictions = pq.read_table(Path(outputs[4]["artifact"]["path"]) / "predictions.parquet").to_pandas()
    assert len(predictions) == outputs[2]["frames"] and set(predictions.participant) == {"P01", "P02"}
    stats = outputs[5]  # report --json prints stats.json
    report = tmp_path / "store/report" / stats["id"]
    people = stats["participants"]
    assert people["participants"] == ["P01", "P02"] and len(people["episodes"]) == 4
    assert people["theta_names"] == ["B[0,0]", "B[1,1]", "B[2,2]"]
    assert (report / "figures/participants_theta.png").is_file() and "θ^_t per participant" in (report / "report.md").read_text()
