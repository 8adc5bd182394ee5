"""One person's live session: the robot's correction each step, its belief updated online, safety, and the log.

Each ``step`` {t, x_t, uH_t} first completes the previous step's frame with x_t (the robot
observes (x_{t-1}, uH_{t-1}, u_{t-1}, x_t), as in evaluate's rollout, so its belief about theta
moves with the person's commands), then asks the robot for its correction a_t at (x_t, uH_t). The
correction is clamped to the task's bound; the person's command always passes through: the
robot only adds, u_t = uH_t + alpha a_t (uR_t = uH_t + a_t). While paused, and for a step that
comes more than 2 dt after the last reply (the watchdog), the correction applied is zero and the
frame is marked; the robot still sees the step, so its belief stays current. Work of a step that
needs nothing from the next (the command filter's update on uH_t) is left to ``settle``, which
the transports run after the reply has gone out; a step whose previous one was not settled does
that work first, so the belief is the same either way. ``stop`` ends the
session at once; ``end`` ends it with the final state, which completes the last frame. In a
session whose condition names the no-teaching strategy (a study's control) no correction is ever
applied, as Passive Learn's robot does, while the robot's belief still follows the person: one
server runs both arms of a study, and both record theta^_t.
"""

from __future__ import annotations

import gc
import resource
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from midle_cli.artifacts.session_log import LogWriter
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.serve.protocol import PROTOCOL, Control, Dims, End, Hello, Message, ProtocolError, Step
from midle_cli.serve.robot import LivePolicy, belief_std, robot
from midle_cli.tasks import TaskState
from midle_cli.teaching.study import NO, parse_condition

WATCHDOG_DTS = 2.0
"""A step later than this many control periods after the last reply gets no correction (the watchdog)."""


def thread_cpu_s() -> float:
    """CPU seconds of the calling thread, at the kernel's accounting resolution (a scheduler tick, often 4 ms).

    Not ``time.thread_time``: on virtual machines its precise per-thread clock can cost milliseconds a read (measured
    1.7 ms median after a stretch of work, in a Firecracker VM), more than a served step's whole compute, while this
    read costs microseconds. Single steps read 0 or a tick; the mean over many steps is the cost per step.
    """
    used = resource.getrusage(resource.RUSAGE_THREAD)
    return used.ru_utime + used.ru_stime


class Turns:
    """The server's compute taken in turns, one session at a time, every waiting step before any settle.

    Small steps run in threads would wait on one another for the interpreter lock, each as long as all of them; in turns
    each runs at once to its end, and the work that waits for no reply (settle) takes the gaps between them.
    """

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._busy, self._waiting = False, 0

    @contextmanager
    def step(self) -> Iterator[None]:
        """A step's turn: as soon as the compute running now ends. No garbage collection runs during it (one takes
        milliseconds here): the next allocation after the step, in a gap, pays for it instead."""
        with self._cv:
            self._waiting += 1
            while self._busy:
                self._cv.wait()
            self._waiting, self._busy = self._waiting - 1, True
        collecting = gc.isenabled()
        gc.disable()
        try:
            yield
        finally:
            if collecting:
                gc.enable()
            self._release()

    @contextmanager
    def gap(self) -> Iterator[None]:
        """A settle's turn: once no step runs or waits."""
        with self._cv:
            while self._busy or self._waiting:
                self._cv.wait()
            self._busy = True
        try:
            yield
        finally:
            self._release()

    def _release(self) -> None:
        with self._cv:
            self._busy = False
            self._cv.notify_all()


def dims(policy: LivePolicy) -> Dims:
    """The sizes a policy's messages are checked against."""
    return Dims(policy.task.n, policy.task.m, policy.task.layout.dim)


def description(policy: LivePolicy) -> dict[str, Any]:
    """What a client needs to drive the task: the reply to describe, and the body of ready."""
    task, layout = policy.task, policy.task.layout
    return {"type": "description", "protocol": PROTOCOL, "policy": policy.artifact.id, "baseline": policy.info.get("baseline"),
            "planner": policy.planner, "task": TaskRecord.of(task).to_json(), "n": task.n, "m": task.m, "d": layout.dim,
            "dt": task.dt, "steps": task.steps, "action_bound": task.action_bound, "alpha": policy.alpha,
            "theta_names": list(layout.names), "theta_low": list(layout.low), "theta_high": list(layout.high),
            "theta_0": list(task.theta_0)}


class Pending(NamedTuple):
    """The last step answered, waiting for x_{t+1} to become a frame."""

    state: TaskState
    u_h: Tensor  # (1, m)
    u: Tensor  # (1, m) executed


class Session:
    """A session of one person with a fresh robot of the served policy."""

    def __init__(self, policy: LivePolicy, hello: Hello, session_id: str, log: LogWriter | None = None,
                 clock: Callable[[], float] = time.monotonic, turns: Turns | None = None):
        task = policy.task
        self.policy, self.task, self.id, self.log, self.clock = policy, task, session_id, log, clock
        layout = task.layout
        prior = hello.theta_0 if hello.theta_0 is not None else np.asarray(task.theta_0, dtype=np.float64)
        outside = [n for n, v, lo, hi in zip(layout.names, prior.tolist(), layout.low, layout.high) if not lo <= v <= hi]
        if outside:
            raise ProtocolError("bad_value", f"hello.theta_0 {prior.tolist()} is outside the task's bounds for {', '.join(outside)} "
                                             f"(low {list(layout.low)}, high {list(layout.high)})")
        self.theta0 = torch.as_tensor(prior, dtype=torch.float64)[None]  # (1, d)
        self.teaching = parse_condition(hello.condition)[0] != NO  # a study's no-teaching condition: no correction is applied
        self.robot = robot(policy, self.theta0, hello.seed or 0)
        self.unknown = torch.full_like(self.theta0, float("nan"))  # the truth the robot is given: none
        self.start, _ = task.initial(1, torch.Generator().manual_seed(0), demo=False)  # an evaluation start's phase and goal
        self.t, self.paused, self.closed = 0, False, False
        self.pending: Pending | None = None
        self.settled = True  # the pending step's command is heeded (settle), or there is none
        self._lock = threading.Lock()  # a step and a settle of this session run one at a time, in whichever thread
        self.turns = turns or Turns()  # shared by every session of a server
        prepare = getattr(self.robot, "prepare", None)  # a planner plans its first step now, where the start is known
        if hello.x_0 is not None and prepare is not None:
            try:
                with self.turns.gap():  # as a settle: other sessions' steps go first
                    prepare(TaskState(torch.as_tensor(hello.x_0, dtype=torch.float64)[None], self.start.phase, self.start.goal))
            except Exception as exc:  # noqa: BLE001 - whatever the planner raised, this session does not open and the server goes on
                raise ProtocolError("robot_failed", f"the robot failed to plan from hello.x_0 ({type(exc).__name__}: "
                                                    f"{str(exc)[:120]})") from None
        self.began = clock()
        self.last_reply: float | None = None  # when the watchdog's clock last started (a reply, or resume)
        self.notified = False  # the watchdog's notice went out for the current wait
        self._final = False  # the session ended with the final state, completing the last frame
        self._record({"e": "hello", "session": session_id, "participant": hello.participant, "condition": hello.condition,
                      "seed": hello.seed, "learner": hello.learner, "theta_0": prior.tolist(),
                      "x_0": None if hello.x_0 is None else hello.x_0.tolist(), "policy": policy.artifact.id,
                      "task": TaskRecord.of(task).to_json(), "alpha": policy.alpha,
                      "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})

    def ready(self) -> dict[str, Any]:
        """The reply to hello: the description, the session's id, the prior theta_0 its robot starts from, and whether it teaches."""
        return {**description(self.policy), "type": "ready", "session": self.id, "theta_0": self.theta0[0].tolist(),
                "teaching": self.teaching}

    def handle(self, message: Message, received: float | None = None) -> dict[str, Any]:
        """The reply to one message of this session (a ProtocolError for one it cannot take); ``received``: as for step."""
        if self.closed:
            raise ProtocolError("bad_state", f"session {self.id} is over; fix: send hello to begin a new one")
        if isinstance(message, Step):
            return self.step(message, received)
        if isinstance(message, End):
            return self.end(message.x)
        if isinstance(message, Control):
            return self.control(message.kind)
        raise ProtocolError("bad_state", f"session {self.id} is open; fix: end it before a new hello")

    def step(self, s: Step, received: float | None = None) -> dict[str, Any]:
        """The robot's correction for step t, after the previous frame was completed with x_t.

        ``received`` (time.perf_counter) is when the transport read the step: compute_ms counts from there, so a wait for the
        server's worker is part of it.
        """
        began = time.perf_counter() if received is None else received
        with self._lock, self.turns.step():
            return self._step(s, began)

    def _step(self, s: Step, began: float) -> dict[str, Any]:
        arrived, cpu = self.clock(), thread_cpu_s()
        if s.t != self.t:
            raise ProtocolError("bad_state", f"step t={s.t} out of order: session {self.id} expects t={self.t}")
        late = self.last_reply is not None and not self.paused and arrived - self.last_reply > WATCHDOG_DTS * self.task.dt
        x, u_h = torch.as_tensor(s.x, dtype=torch.float64)[None], torch.as_tensor(s.u_h, dtype=torch.float64)[None]
        try:
            state = self._observe(x)
            proposed = self.robot.act(s.t, state, u_h, self.unknown)
            belief, std = self.robot.belief(), belief_std(self.robot)
        except Exception as exc:  # noqa: BLE001 - whatever the policy or filter raised, the session ends and the server goes on
            self.close("failed")
            raise ProtocolError("robot_failed", f"the robot failed at step {s.t} ({type(exc).__name__}: {str(exc)[:120]}); "
                                                f"session {self.id} is over") from None
        bound = self.task.action_bound
        a = proposed.to(torch.float64).reshape(u_h.shape).clamp(-bound, bound)
        if not bool(torch.isfinite(a).all()):
            self.close("failed")
            raise ProtocolError("robot_failed", f"the robot's correction at step {s.t} is not finite; session {self.id} is over")
        applied = a if self.teaching and not (self.paused or late) else torch.zeros_like(a)
        u = u_h + self.policy.alpha * applied
        self.pending, self.settled = Pending(state, u_h, u), False
        u_r, hat = (u_h + applied)[0].numpy(), None if belief is None else belief[0].to(torch.float64).numpy()
        spread = None if std is None else std[0].numpy()
        compute_ms, cpu_ms = 1000.0 * (time.perf_counter() - began), 1000.0 * (thread_cpu_s() - cpu)
        reply = {"type": "action", "t": s.t, "u_r": u_r, "u": u[0].numpy(), "a": applied[0].numpy(), "theta_hat": hat,
                 "theta_std": spread, "compute_ms": compute_ms, "cpu_ms": cpu_ms, "watchdog": late, "paused": self.paused}
        self._record({"e": "step", "t": s.t, "x": s.x.tolist(), "goal": state.goal[0].tolist(), "u_h": s.u_h.tolist(),
                      "a": applied[0].tolist(), "proposed": a[0].tolist(), "u_r": u_r.tolist(), "u": u[0].tolist(),
                      "theta_hat": None if hat is None else hat.tolist(), "theta_std": None if spread is None else spread.tolist(),
                      "compute_ms": compute_ms, "watchdog": late, "paused": self.paused, "arrival_s": arrived - self.began,
                      "theta": None if s.theta is None else s.theta.tolist()})
        self.t += 1
        self.last_reply, self.notified = self.clock(), False
        return reply

    def settle(self, wait: bool = True) -> None:
        """Between steps: the robot heeds the last step's command ahead of its next state (its ``heed``, where it has one).

        Without ``wait`` a session whose step is running is left alone (that step does the work). A failure leaves the robot
        as it was: the next step's observe does the same work again and reports it.
        """
        if not self._lock.acquire(blocking=wait):
            return
        try:
            heed = getattr(self.robot, "heed", None)
            if self.settled or self.closed or self.pending is None or heed is None:
                return
            self.settled = True
            with suppress(Exception):  # observe repeats the work and reports the failure as robot_failed
                heed(self.pending.state, self.pending.u_h, self.pending.u)
        finally:
            self._lock.release()

    def _observe(self, x: Tensor) -> TaskState:
        """The state at x_t: the start at t = 0, else the task's next state after the pending step, which the robot observes."""
        if self.pending is None:
            return TaskState(x, self.start.phase, self.start.goal)
        state = self.task.advance(self.pending.state, x)
        self.robot.observe(self.pending.state, self.pending.u_h, self.pending.u, state)
        return state

    def control(self, kind: str) -> dict[str, Any]:
        """pause (no corrections until resume), resume, or stop (the session ends at once)."""
        if kind == "stop":
            self.close("stopped")
            return {"type": "stopped", "session": self.id, "frames": self.frames}
        self.paused = kind == "pause"
        if not self.paused:
            self.last_reply, self.notified = self.clock(), False  # the watchdog counts from the resume, not from the last step before the pause
        self._record({"e": kind, "t": self.t})
        return {"type": "paused" if self.paused else "resumed", "t": self.t}

    def watchdog_due(self) -> float | None:
        """When, by the session's clock, a step is overdue (None while paused, before the first step or once closed)."""
        if self.closed or self.paused or self.last_reply is None or self.notified:
            return None
        return self.last_reply + WATCHDOG_DTS * self.task.dt

    def watchdog(self) -> dict[str, Any]:
        """The notice sent when no step came within 2 dt: add no correction until the next reply."""
        self.notified = True
        self._record({"e": "watchdog", "t": self.t})
        return {"type": "watchdog", "t": self.t, "a": np.zeros(self.task.m), "message": f"no step within {WATCHDOG_DTS:g} x dt "
                f"({WATCHDOG_DTS * self.task.dt:g} s): apply no correction until the next action"}

    def end(self, x: np.ndarray | None) -> dict[str, Any]:
        """End the session; the final state x_T completes the last frame."""
        self.close("ended", x)
        return {"type": "ended", "session": self.id, "frames": self.frames}

    @property
    def frames(self) -> int:
        """Complete frames so far: every step but a last one still waiting for its next state."""
        return self.t - (1 if self.pending is not None and not self._final else 0)

    def close(self, outcome: str, x: np.ndarray | None = None) -> None:
        """End the session with an outcome (ended, stopped, disconnected, failed); the log is made durable."""
        if self.closed:
            return
        self.closed, self._final = True, x is not None and self.pending is not None
        self._record({"e": "end", "outcome": outcome, "x": None if x is None else x.tolist(), "t": self.t})
        if self.log is not None:
            self.log.close()

    def _record(self, record: dict[str, Any]) -> None:
        if self.log is not None:
            self.log.append(record)
