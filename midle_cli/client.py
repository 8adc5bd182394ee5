"""A robot's client of `midle serve`, to embed in a lab's robot code: one synchronous ``step()`` per control step.

It needs only ``websockets``, ``msgpack`` and ``numpy`` (this file can be copied into a project that
does not install midle)::

    from midle_cli.client import Client

    with Client("ws://127.0.0.1:8765") as robot:
        ready = robot.hello("p01", condition="active-teaching")
        for t in range(ready["steps"]):
            action = robot.step(x, u_h)      # x_t (n,), the person's command uH_t (m,)
            send_velocity(action.u)          # the executed command uH_t + alpha a_t
            x = read_state()
        robot.end(x)                         # the final state completes the last frame

Messages are msgpack with numpy arrays (``encoding="json"`` sends text frames of JSON, for
debugging). An ``error`` reply raises ``ServerError``; the server's watchdog notices (no step
within 2 dt) are kept in ``notices``. docs/live.md describes every message.
"""

from __future__ import annotations

import json
from types import TracebackType
from typing import Any, NamedTuple

import msgpack
import numpy as np
from websockets.sync.client import connect

PROTOCOL = 1


class ServerError(Exception):
    """The server answered with an error: ``code`` (docs/live.md lists them), and whether the session is over (``fatal``)."""

    def __init__(self, code: str, message: str, fatal: bool = False):
        super().__init__(f"{code}: {message}")
        self.code, self.fatal = code, fatal


class Action(NamedTuple):
    """The server's answer to one step."""

    t: int
    u_r: np.ndarray  # (m,) the robot's command uR_t = uH_t + a_t
    u: np.ndarray  # (m,) the executed command uH_t + alpha a_t: what the robot should apply
    a: np.ndarray  # (m,) the correction applied (zero while paused or after the watchdog)
    theta_hat: np.ndarray | None  # (d,) the robot's belief about the person's theta_t
    theta_std: np.ndarray | None  # (d,) its standard deviation, where the robot keeps one
    compute_ms: float  # the server's compute for this step
    watchdog: bool  # the step came more than 2 dt after the last reply: no correction
    paused: bool
    cpu_ms: float = float("nan")  # the CPU time the server's thread spent on it (on busy cores less than compute_ms)


def _packable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value, dtype="<f8").reshape(-1)
        return {"__ndarray__": True, "data": array.tobytes(), "dtype": "<f8", "shape": [int(array.size)]}
    return value


def _unpacked(value: Any) -> Any:
    if isinstance(value, dict) and value.get("__ndarray__") is True:
        return np.frombuffer(value["data"], dtype=value["dtype"]).reshape(value["shape"]).astype(np.float64)
    if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return np.asarray(value, dtype=np.float64)
    return value


class Client:
    """One connection to a server; sessions run one after another on it (hello ... end)."""

    def __init__(self, url: str = "ws://127.0.0.1:8765", *, token: str | None = None, encoding: str = "msgpack",
                 timeout: float = 30.0):
        if encoding not in ("msgpack", "json"):
            raise ValueError(f"encoding must be msgpack or json, got {encoding!r}")
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:  # websockets 17 asks to be told that the connection is used directly
            self._ws = connect(url, additional_headers=headers, compression=None, max_size=2**24, open_timeout=timeout, legacy=True)
        except TypeError:  # an older websockets has no such flag, and connects directly
            self._ws = connect(url, additional_headers=headers, compression=None, max_size=2**24, open_timeout=timeout)
        self.binary, self.timeout = encoding == "msgpack", timeout
        self.t = 0
        self.notices: list[dict[str, Any]] = []

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one message and return its reply (watchdog notices on the way are kept in ``notices``)."""
        if self.binary:
            self._ws.send(msgpack.packb({k: _packable(v) for k, v in message.items()}, use_bin_type=True))
        else:
            self._ws.send(json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in message.items()}))
        while True:
            raw = self._ws.recv(timeout=self.timeout)
            reply = msgpack.unpackb(raw, raw=False) if isinstance(raw, bytes) else json.loads(raw)
            reply = {k: _unpacked(v) for k, v in reply.items()}
            if reply.get("type") == "watchdog":
                self.notices.append(reply)
                continue
            if reply.get("type") == "error":
                raise ServerError(str(reply.get("code")), str(reply.get("message")), bool(reply.get("fatal")))
            return reply

    def describe(self) -> dict[str, Any]:
        """What the server serves: the task, its sizes n, m, d, dt, steps, the action bound, alpha and the policy."""
        return self.request({"type": "describe"})

    def hello(self, participant: str, condition: str = "", *, theta_0: Any = None, seed: int | None = None,
              learner: str | None = None, x_0: Any = None) -> dict[str, Any]:
        """Begin a session; returns ``ready``: the task, its sizes n, m, d, dt, steps, the action bound and alpha.

        ``x_0``, the state the first step will bring where it is known, lets a planner plan that step before ``ready``.
        """
        message: dict[str, Any] = {"type": "hello", "protocol": PROTOCOL, "participant": participant, "condition": condition}
        for key, value in (("theta_0", theta_0), ("seed", seed), ("learner", learner), ("x_0", x_0)):
            if value is not None:
                message[key] = np.asarray(value, dtype=np.float64) if key in ("theta_0", "x_0") else value
        self.t = 0
        return self.request(message)

    def step(self, x: Any, u_h: Any, *, theta: Any = None) -> Action:
        """The robot's answer to the state x_t and the person's command uH_t (``theta``: a simulated person's truth, recorded)."""
        message: dict[str, Any] = {"type": "step", "t": self.t, "x": np.asarray(x, dtype=np.float64),
                                   "u_h": np.asarray(u_h, dtype=np.float64)}
        if theta is not None:
            message["theta"] = np.asarray(theta, dtype=np.float64)
        r = self.request(message)
        self.t += 1
        return Action(int(r["t"]), r["u_r"], r["u"], r["a"], r.get("theta_hat"), r.get("theta_std"), float(r["compute_ms"]),
                      bool(r["watchdog"]), bool(r["paused"]), float(r.get("cpu_ms", float("nan"))))

    def pause(self) -> dict[str, Any]:
        """No corrections until resume (the steps still go to the robot's belief)."""
        return self.request({"type": "pause"})

    def resume(self) -> dict[str, Any]:
        """Corrections again."""
        return self.request({"type": "resume"})

    def stop(self) -> dict[str, Any]:
        """End the session at once (an emergency stop: the last step's frame is dropped)."""
        return self.request({"type": "stop"})

    def end(self, x: Any = None) -> dict[str, Any]:
        """End the session; the final state x_T completes the last step's frame."""
        message: dict[str, Any] = {"type": "end"}
        if x is not None:
            message["x"] = np.asarray(x, dtype=np.float64)
        return self.request(message)

    def close(self) -> None:
        """Close the connection (an open session is recorded as disconnected)."""
        self._ws.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
