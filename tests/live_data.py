"""A small store of policies to serve live, shared by the serve tests: built once per test run, copied per test."""

from __future__ import annotations

import queue
import shutil
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import pytest
from typer.testing import CliRunner

from midle_cli.artifacts import Store
from midle_cli.cli import app

PPO = ["--timesteps", "256", "--n-envs", "8", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64"]
LANDER_STEPS = 10


class LiveStore(NamedTuple):
    """A store with an f_phi fitted for the command filter and the policies built on it."""

    root: Path
    model: str
    ppo: str  # active-teach, PPO, tracking theta with the command filter
    mpc: str  # active-teach, a planner through f_phi
    oracle: str  # PPO oracle: cannot be served


def _run(*args: str) -> dict[str, Any]:
    import json

    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return dict(json.loads(result.stdout))


@pytest.fixture(scope="session")
def live_base(tmp_path_factory: pytest.TempPathFactory) -> LiveStore:
    """The lunar lander in miniature: 12 demos of 10 steps, gradient-step f_phi with a start per episode, three policies."""
    root = tmp_path_factory.mktemp("live") / "store"
    s = ["--store", str(root)]
    _run("simulate", "--task", "lunar-lander", "--episodes", "12", "--steps", str(LANDER_STEPS), *s)
    model = _run("fit", "--epochs", "1", "--set", "fit.arch=gradient-step", "--set", "fit.start=episode",
                 "--set", "fit.response_episodes=0", *s)["artifact"]["id"]
    ppo = _run("teach", "--baseline", "active-teach", *PPO, *s)["artifact"]["id"]
    mpc = _run("teach", "--baseline", "active-teach", "--planner", "mpc", "--set", "teach.mpc.horizon=2",
               "--set", "teach.mpc.iterations=2", *s)["artifact"]["id"]
    oracle = _run("teach", "--baseline", "oracle", *PPO, *s)["artifact"]["id"]
    return LiveStore(root, model, ppo, mpc, oracle)


@pytest.fixture
def live_store(live_base: LiveStore, tmp_path: Path) -> LiveStore:
    """A copy of the live store for one test to write into."""
    root = tmp_path / "store"
    shutil.copytree(live_base.root, root, ignore=shutil.ignore_patterns(".locks", ".lock", ".tmp"))
    return live_base._replace(root=root)


@contextmanager
def serving(store: Store, **request: Any) -> Iterator[tuple[str, threading.Event, queue.Queue[Any]]]:
    """`midle serve` in a thread on a free loopback port: yields (url, stop, outcome); the run's result is put on outcome at exit."""
    from midle_cli.serve import service

    announced: queue.Queue[str] = queue.Queue()
    outcome: queue.Queue[Any] = queue.Queue()
    stop = threading.Event()

    def run() -> None:
        try:
            outcome.put(service.serve(store, service.ServeRequest(port=0, **request), announced.put, stop))
        except BaseException as exc:  # noqa: BLE001 - handed to the test, which raises it
            outcome.put(exc)
            announced.put("")

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    url = announced.get(timeout=120)
    if not url:
        raise outcome.get()
    try:
        yield url, stop, outcome
    finally:
        stop.set()
        thread.join(timeout=60)
