"""Shared fixtures: small stores in tmp_path and a CLI runner that keeps stderr apart."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import sys
from collections.abc import Generator
from pathlib import Path
from types import ModuleType
from typing import Any

# scipy's LAPACK on 2 x 2 systems (the tests' DARE references) gains nothing from BLAS threads, and their hand-offs make each
# call 7x slower on busy cores; set before scipy loads its BLAS, and inherited by the xdist workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402
from live_data import live_base, live_store  # noqa: F401, E402 - the policies the serve tests serve
from pipeline_data import study_store  # noqa: F401, E402 - the miniature pipeline study shared by the pipeline, gc and cron tests
from typer.testing import CliRunner, Result  # noqa: E402

from midle_cli.cli import app  # noqa: E402

# one thread per xdist worker: two workers on two cores, each with two threads, would fight over them
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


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
        workers = getattr(config.option, "numprocesses", None)
        n = f"-n {workers} " if workers else ""
        terminalreporter.write_line(f"tests ran in a shuffled order: replay it with pytest {n}--randomly-seed={seed} "
                                    "(or -p no:randomly for file order)")


EXTRAS = {"msgpack": "serve", "websockets": "serve", "h5py": "hdf5", "rosbags": "ros", "zenoh": "ros2", "mcap": "mcap",
          "mcap_ros1": "mcap", "mcap_ros2": "mcap", "dask": "dask", "distributed": "dask"}
"""The top-level module of each optional extra's packages, and the extra (pyproject.toml) that installs it."""
MISSING = re.compile(r"No module named '([A-Za-z0-9_]+)")


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Generator[None, pytest.CollectReport, pytest.CollectReport]:
    """A test module that cannot be imported because an extra is not installed is skipped, naming the extra, not an error.

    So `pip install -e '.[dev]'` alone runs the suite: the modules of the serve, hdf5, ros, mcap and
    dask extras skip with a reason. Any other import error stays an error.
    """
    report = yield
    found = MISSING.search(str(report.longrepr)) if report.failed and isinstance(collector, pytest.Module) else None
    if found and found.group(1) in EXTRAS and importlib.util.find_spec(found.group(1)) is None:
        extra = EXTRAS[found.group(1)]
        reason = f"Skipped: needs the {extra} extra ({found.group(1)} is not installed; pip install -e '.[dev,{extra}]')"
        return pytest.CollectReport(report.nodeid, "skipped", (str(collector.path), 0, reason), [], sections=report.sections)
    return report


def script(path: Path) -> ModuleType:
    """A script of the repository (claims/, benchmarks/, data/examples/) as a fresh module: scripts are not part of the package.

    It is registered under its name where no module holds it yet, for the dataclasses that look their module up.
    """
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(path.stem, module)
    spec.loader.exec_module(module)
    return module


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under a folder with its bytes (to assert that a store did not change)."""
    if not root.exists():
        return {}
    # the lock files readers take on their inputs are not content
    files = (p for p in sorted(root.rglob("*")) if p.is_file() and p.relative_to(root).parts[0] != ".locks")
    return {str(p.relative_to(root)): p.read_bytes() for p in files}
