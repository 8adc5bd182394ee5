"""A whole `midle serve` run: recover what killed runs left, check the policy and the bind, serve, publish the sessions.

SIGINT and SIGTERM end a WebSocket or ROS 2 run cleanly (open sessions are recorded as
disconnected); a ``--stdio`` run ends at the end of its input. Either way the run's sessions are
then published as one demos artifact (``stages/serve.py``).
"""

from __future__ import annotations

import gc
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from midle_cli.artifacts import Store
from midle_cli.errors import ArtifactError, UsageError, require
from midle_cli.serve import robot as live_robot
from midle_cli.serve.protocol import MAX_MESSAGE_BYTES, Hello, ProtocolError, Step
from midle_cli.serve.server import Hub, check_bind, run_stdio, run_websocket
from midle_cli.serve.session import Session
from midle_cli.stages import serve as publication
from midle_cli.stages.common import StageResult


@dataclass(frozen=True)
class ServeRequest:
    """What `midle serve` was asked: the policy, the transport and its limits."""

    policy: str | None = None  # policy artifact reference (None: latest)
    host: str = "127.0.0.1"
    port: int = 8765
    stdio: bool = False
    ros2: dict[str, Any] | None = None  # the ROS 2 bridge's settings (serve/ros2.py), or None
    token_file: Path | None = None
    max_sessions: int | None = None  # end the run after this many sessions have ended
    max_message_bytes: int = MAX_MESSAGE_BYTES
    participant: str = "ros2"  # the ROS 2 session's participant and condition
    condition: str = ""
    warm_iterations: int | None = None  # a planner's iterations per warm-started step (None: serve's default; 0: the policy's)

    def check(self) -> None:
        """A UsageError for settings that cannot go together or are out of range."""
        if self.stdio and self.ros2 is not None:
            raise UsageError("--stdio and --ros2 are two transports; fix: give one of them")
        require(0 <= self.port <= 65535, "--port", "0 to 65535 (0: any free port)", self.port)
        require(self.max_sessions is None or self.max_sessions >= 1, "--max-sessions", ">= 1", self.max_sessions,
                "leave it out to serve until stopped")
        require(self.warm_iterations is None or self.warm_iterations >= 0, "--warm-iterations",
                ">= 0 (0: the policy's own teach.mpc)", self.warm_iterations)
        require(256 <= self.max_message_bytes <= 2**24, "--max-message-bytes", f"256 to {2**24}",
                self.max_message_bytes)


def recover(store: Store) -> list[StageResult]:
    """Publish the sessions of every run whose server is gone without publishing them (killed)."""
    with store.holding():
        return publication.recover(store)


@contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` (the main thread only; elsewhere, as in tests, the caller sets it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in before:
        signal.signal(s, lambda *_: stop.set())
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)


def warm_up(policy: live_robot.LivePolicy) -> None:
    """Two steps of a throwaway session (no log) before serving: a broken policy fails here, and the first calls of the robot's
    network and filter, which cost seconds once per process, are paid here rather than in a person's session."""
    start, _ = policy.task.initial(1, torch.Generator().manual_seed(0), demo=False)
    session = Session(policy, Hello("warm-up"), "warm-up")
    x, u_h = start.x[0].numpy(), np.zeros(policy.task.m)
    try:
        session.step(Step(0, x, u_h))
        session.settle()
        session.step(Step(1, x, u_h))
    except ProtocolError as exc:
        raise ArtifactError(f"policy {policy.artifact.id}: its robot fails on a step ({exc}); fix: re-run `midle teach` with --force") from None
    gc.collect()
    gc.freeze()  # what was built up to here (torch, the policy) lives as long as the server: no collection walks it again


def serve(store: Store, request: ServeRequest, announce: Callable[[str], None], stop: threading.Event | None = None) -> dict[str, Any]:
    """Serve the policy until stopped; returns what was recovered first, the run, its sessions and the demos published."""
    request.check()
    token = None if request.stdio else check_bind(request.host, request.token_file)
    stop = stop or threading.Event()
    recovered = recover(store)
    torch.set_num_threads(1)  # each step is small: one thread is fastest, and leaves the other cores to other sessions
    with store.holding():
        policy = live_robot.serving(live_robot.load_policy(store, request.policy), request.warm_iterations)
        for art in [policy.artifact] + ([store.load("model", policy.info["model"])] if policy.model else []):
            store.hold(art)
        warm_up(policy)
        hub = Hub(store, policy, max_sessions=request.max_sessions, limit=request.max_message_bytes)
        try:
            with _stop_on_signals(stop):
                _transport(hub, request, token, stop, announce)
        finally:
            run = hub.release()
            gc.unfreeze()  # the process may go on (a test, a caller): its objects are collectable again
        published = publication.publish_run(store, run)
    return {"recovered": [r.as_json() for r in recovered], "run": run.name, "sessions": hub.ended, "policy": policy.artifact.id,
            "demos": published.as_json() if published else None}


def _transport(hub: Hub, request: ServeRequest, token: str | None, stop: threading.Event, announce: Callable[[str], None]) -> None:
    if request.stdio:
        announce("stdio (JSON lines)")
        with suppress(KeyboardInterrupt):
            run_stdio(hub, sys.stdin.buffer, sys.stdout)
    elif request.ros2 is not None:
        from midle_cli.serve.ros2 import Ros2Settings, run_ros2

        settings = Ros2Settings.of(request.ros2)
        run_ros2(hub, settings, request.participant, request.condition, stop, announce)
    else:
        run_websocket(hub, request.host, request.port, token, stop, announce)
