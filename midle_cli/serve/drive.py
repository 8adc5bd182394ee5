"""`midle drive`: a simulated participant (a learner of the zoo, seeded) playing live sessions against a server.

Session i draws from ``Generator(seed + i)`` in the order `simulate --policy --episodes 1 --seed
seed + i` draws: the evaluation start, then each step's command uH_t from the learner, whose
theta moves with the executed command the server returns; x_{t+1} comes from the task's own
physics. So with a deterministic policy a session's frames equal that simulate run's. It plays as
fast as the server answers, or in real time (one step per task.dt).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.client import Client, ServerError
from midle_cli.errors import InvalidInputError, UsageError, require
from midle_cli.learners import Learner, LearnerConfig, learner_config
from midle_cli.tasks import Task


class Played(NamedTuple):
    """One session as the participant saw it."""

    session: str
    participant: str
    seed: int
    theta: np.ndarray  # (T, d) the participant's true theta_t
    theta_hat: np.ndarray  # (T, d) the robot's belief at each step (NaN where it holds none)
    x: np.ndarray  # (T + 1, n) the states, the final one included
    u: np.ndarray  # (T, m) executed commands
    compute_ms: np.ndarray  # (T,) the server's compute per step
    cpu_ms: np.ndarray  # (T,) the server thread's CPU time per step
    round_trip_ms: np.ndarray  # (T,) from sending the step to its answer, as the participant measured it
    frames: int  # frames the server reported at the end
    ready_ms: float  # from sending hello to its ready, as the participant measured it (a planner's first search is in it)

    def summary(self) -> dict[str, Any]:
        """The session in numbers: frames, the final theta and belief, the server's compute percentiles."""
        return {"session": self.session, "participant": self.participant, "seed": self.seed, "frames": self.frames,
                "theta_final": self.theta[-1].tolist(), "theta_hat_final": self.theta_hat[-1].tolist(),
                "compute_ms_p50": float(np.percentile(self.compute_ms, 50)), "compute_ms_p99": float(np.percentile(self.compute_ms, 99)),
                "round_trip_ms_p50": float(np.percentile(self.round_trip_ms, 50))}


def task_of(ready: dict[str, Any]) -> Task:
    """The task a server's ready reply describes."""
    return TaskRecord.from_json(ready["task"], "the server's ready reply").build()


def play(client: Client, task: Task, cfg: LearnerConfig, participant: str, condition: str, seed: int,
         steps: int | None = None, realtime: bool = False, opened: Callable[[], object] | None = None) -> Played:
    """Play one session: hello, one step per control period of the learner under the robot's corrections, end.

    ``opened`` is called once the session is open, before its first step (several participants can start together).
    """
    generator = torch.Generator().manual_seed(seed)
    state, theta0 = task.initial(1, generator, demo=False)
    sent = time.perf_counter()
    ready = client.hello(participant, condition, seed=seed, learner=cfg.name, x_0=state.x[0].numpy())
    ready_ms = 1000.0 * (time.perf_counter() - sent)
    if opened is not None:
        opened()
    learner = Learner(task, cfg)
    ls = learner.init(theta0)
    rows: dict[str, list[Any]] = {k: [] for k in ("theta", "theta_hat", "x", "u", "compute_ms", "cpu_ms", "round_trip_ms")}
    tick = time.monotonic()
    for _ in range(task.steps if steps is None else steps):
        u_h = learner.act(ls, state, generator)
        sent = time.perf_counter()
        action = client.step(state.x[0].numpy(), u_h[0].numpy(), theta=ls.theta[0].numpy())
        rows["round_trip_ms"].append(1000.0 * (time.perf_counter() - sent))
        u = torch.as_tensor(action.u, dtype=torch.float64)[None]
        next_state = task.advance(state, task.next_state(state, u))
        hat = np.full(task.layout.dim, np.nan) if action.theta_hat is None else action.theta_hat
        for key, value in (("theta", ls.theta[0].numpy()), ("x", state.x[0].numpy()), ("u", action.u), ("theta_hat", hat),
                           ("compute_ms", action.compute_ms), ("cpu_ms", action.cpu_ms)):
            rows[key].append(value)
        ls = learner.update(ls, state, u_h, u, next_state.x)
        state = next_state
        if realtime:
            tick += task.dt
            time.sleep(max(0.0, tick - time.monotonic()))
    ended = client.end(state.x[0].numpy())
    rows["x"].append(state.x[0].numpy())
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    return Played(str(ready["session"]), participant, seed, arrays["theta"], arrays["theta_hat"], arrays["x"], arrays["u"],
                  arrays["compute_ms"], arrays["cpu_ms"], arrays["round_trip_ms"], int(ended["frames"]), ready_ms)


def learner_settings(task: Task, name: str | None, sets: list[str]) -> LearnerConfig:
    """The learner a participant follows: the task's default (or ``name``) with ``learner.KEY=VALUE`` overrides (JSON values)."""
    overrides: dict[str, object] = {}
    fields = set(LearnerConfig.__dataclass_fields__) - {"name"}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep or not key.startswith("learner.") or key.removeprefix("learner.") not in fields:
            raise UsageError(f"--set {item}: expected learner.KEY=VALUE with KEY one of {', '.join(sorted(fields))}")
        try:
            overrides[key.removeprefix("learner.")] = json.loads(value)
        except ValueError:
            overrides[key.removeprefix("learner.")] = value
    cfg = learner_config(task, name, overrides)
    cfg.validate(task)
    return cfg


def drive(url: str, *, sessions: int, seed: int, learner: str | None = None, sets: list[str] | None = None, steps: int | None = None,
          participant: str = "sim", condition: str = "", realtime: bool = False, token: str | None = None,
          encoding: str = "msgpack", timeout: float = 60.0, opened: Callable[[], object] | None = None) -> list[Played]:
    """Play ``sessions`` sessions one after another on one connection, session i seeded ``seed + i``.

    ``timeout`` bounds the wait for each answer (a hello builds the session's robot); ``opened`` is passed to ``play``.
    """
    require(sessions >= 1 and (steps is None or steps >= 1), "--sessions and --steps", ">= 1",
            f"{sessions} and {steps}")
    require(encoding in ("msgpack", "json"), "--encoding", "msgpack or json", repr(encoding))
    try:
        client = Client(url, token=token, encoding=encoding, timeout=timeout)
    except (OSError, InvalidURI, InvalidHandshake, TimeoutError) as exc:
        refused = isinstance(exc, InvalidStatus) and exc.response.status_code == 401
        raise UsageError(f"cannot connect to {url}: {'the server refused the token' if refused else exc}; "
                         f"fix: {'give the --token-file the server was started with' if refused else 'start `midle serve` there'}") from None
    played = []
    try:
        with client:
            task = task_of(client.describe())
            cfg = learner_settings(task, learner, sets or [])
            for i in range(sessions):
                played.append(play(client, task, cfg, f"{participant}-{seed + i}", condition, seed + i, steps, realtime, opened))
    except ServerError as exc:
        raise InvalidInputError(f"the server at {url} answered {exc}") from None
    except (ConnectionClosed, TimeoutError) as exc:
        raise InvalidInputError(f"the connection to {url} ended: {exc}; {len(played)} session(s) were played") from None
    return played


def read_token(path: Path | None) -> str | None:
    """The token in --token-file (None without one); a UsageError names a file that cannot be read."""
    if path is None:
        return None
    try:
        return path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"--token-file {path}: cannot read it ({exc}); fix: give the file the server was started with") from None
