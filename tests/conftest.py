"""Shared fixtures: small stores in tmp_path and a CLI runner that keeps stderr apart."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from live_data import live_base, live_store  # noqa: F401 - the policies the serve tests serve
from pipeline_data import study_store  # noqa: F401 - the miniature pipeline study shared by the pipeline, gc and cron tests
from typer.testing import CliRunner, Result

from midle_cli.cli import app

torch.set_num_threads(2)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    """An empty store folder."""
    return tmp_path / "store"


def invoke(*args: str, env: dict[str, str] | None = None) -> Result:
    """Run `midle ARGS` in-process (stdout and stderr kept apart): invoke("simulate", "--episodes", "3") -> typer's Result."""
    return CliRunner().invoke(app, list(args), env=env, catch_exceptions=False)


def run_json(*args: str) -> Any:
    """Run `midle ARGS --json` in-process and return what it printed; the test fails with its stderr unless it exits 0."""
    result = invoke(*args, "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture
def cli():
    """Invoke `midle` in-process: cli("simulate", "--episodes", "3") -> typer's Result."""
    return invoke


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter, config: pytest.Config) -> None:
    """Print pytest-randomly's seed even under -q, so a failure that depends on the order can be replayed."""
    seed = getattr(config.option, "randomly_seed", None)
    if seed is not None and config.pluginmanager.hasplugin("randomly"):
        terminalreporter.write_line(f"tests ran in a shuffled order: replay it with pytest --randomly-seed={seed} (or -p no:randomly for file order)")


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under a folder with its bytes (to assert that a store did not change)."""
    if not root.exists():
        return {}
    # the lock files readers take on their inputs are not content
    files = (p for p in sorted(root.rglob("*")) if p.is_file() and p.relative_to(root).parts[0] != ".locks")
    return {str(p.relative_to(root)): p.read_bytes() for p in files}
