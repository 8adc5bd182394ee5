"""Shared fixtures: small stores in tmp_path and a CLI runner that keeps stderr apart."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from pipeline_data import study_store  # noqa: F401 - the miniature pipeline study shared by the pipeline, gc and cron tests
from typer.testing import CliRunner

from midle_cli.cli import app

torch.set_num_threads(2)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    """An empty store folder."""
    return tmp_path / "store"


@pytest.fixture
def cli():
    """Invoke `midle` in-process: cli("simulate", "--episodes", "3") -> click Result."""
    runner = CliRunner()

    def invoke(*args: str, env: dict[str, str] | None = None):
        return runner.invoke(app, list(args), env=env, catch_exceptions=False)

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
