"""`midle serve`'s transports: WebSocket (msgpack or JSON frames) and ``--stdio`` (JSON lines), over one ``Hub``.

The hub holds the served policy, the run's session logs and the count of sessions; a
``Conversation`` is one connection's exchange (hello opens a session, the session takes the
rest), the same for every transport. Messages are answered in worker threads, each connection's
in order; the sessions' steps take turns (``Turns``), each running to its end before the next
starts, and each session's settle (the work its last step left that no reply waits for) runs in
the next gap between steps. A planner's slow step holds up the other sessions' steps: serve a
planner to one person at a time. Binding anything but a loopback address needs a token, which a WebSocket
client sends as ``Authorization: Bearer TOKEN`` in its handshake; without it the handshake is
answered 401 and no message is read.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import queue
import threading
import time
from collections.abc import Callable
from http import HTTPStatus
from pathlib import Path
from typing import IO, Any

from midle_cli.artifacts import Store
from midle_cli.artifacts.session_log import RunFolder
from midle_cli.errors import UsageError
from midle_cli.serve.protocol import MAX_MESSAGE_BYTES, Describe, Hello, ProtocolError, decode, encode, parse
from midle_cli.serve.robot import LivePolicy
from midle_cli.serve.session import Session, Turns, description, dims

HARD_CAP = 16 * 2**20
"""Largest WebSocket frame read at all: one up to here but over the message limit is answered too_large and the session goes on;
a longer one closes the connection with 1009 (message too big)."""


class Hub:
    """What every connection of one server run shares: the policy, the run folder and the count of ended sessions."""

    def __init__(self, store: Store, policy: LivePolicy, *, max_sessions: int | None = None, limit: int = MAX_MESSAGE_BYTES,
                 clock: Callable[[], float] = time.monotonic):
        self.store, self.policy, self.max_sessions, self.limit, self.clock = store, policy, max_sessions, limit, clock
        self.dims = dims(policy)
        self.run = RunFolder(store.root)
        self.ended = 0
        self.done = threading.Event()  # set once max_sessions sessions have ended
        self._lock = threading.Lock()
        self.turns = Turns()  # every session's compute, in turns
        self._settles: queue.Queue[Session | None] = queue.Queue()
        threading.Thread(target=self._settler, name="midle-serve-settle", daemon=True).start()

    def settle_later(self, session: Session) -> None:
        """Run the session's settle in the next gap between steps (of any session)."""
        self._settles.put(session)

    def _settler(self) -> None:
        while (session := self._settles.get()) is not None:
            with self.turns.gap():
                session.settle(wait=False)  # its step, if one came meanwhile, does the work itself

    def open(self, hello: Hello) -> Session:
        """A new session with its own log and robot."""
        with self._lock:
            sid, log = self.run.new_log()
        try:
            return Session(self.policy, hello, sid, log, self.clock, self.turns)
        except BaseException:
            log.close()
            raise

    def closed(self) -> None:
        """Count an ended session; the run is done once max_sessions have ended."""
        with self._lock:
            self.ended += 1
            if self.max_sessions is not None and self.ended >= self.max_sessions:
                self.done.set()

    def release(self) -> Path:
        """End the run (its lock is let go); returns its folder, for publication."""
        self._settles.put(None)
        self.run.release()
        return self.run.path


class Conversation:
    """One connection's exchange with the hub: at most one open session at a time."""

    def __init__(self, hub: Hub):
        self.hub = hub
        self.session: Session | None = None

    def answer(self, raw: bytes | str, received: float | None = None) -> dict[str, Any]:
        """The reply to one raw message (an ``error`` reply for a bad one); ``received``: when it was read (Session.step)."""
        session = self.session
        try:
            message = parse(decode(raw, self.hub.limit), self.hub.dims)
            if isinstance(message, Describe):
                return description(self.hub.policy)
            if isinstance(message, Hello):
                if session is not None and not session.closed:
                    raise ProtocolError("bad_state", f"session {session.id} is open; fix: end it before a new hello")
                self.session = self.hub.open(message)
                return self.session.ready()
            if session is None or session.closed:
                raise ProtocolError("bad_state", "no session is open; fix: send hello first")
            return session.handle(message, received)
        except ProtocolError as exc:
            return exc.reply()
        except Exception as exc:  # noqa: BLE001 - a store or log that fails ends this session, never the server
            failed = self.session
            if failed is not None and not failed.closed:
                failed.closed = True  # its log cannot be trusted to take an end record: what it holds is kept
                if failed.log is not None:
                    failed.log.close()
            return ProtocolError("server_failed", f"{type(exc).__name__}: {str(exc)[:200]}; the session is over").reply()
        finally:
            if session is not None and session.closed and self.session is session:
                self.session = None
                self.hub.closed()

    def settle(self) -> None:
        """The open session's work left for the time between steps (Session.settle), now."""
        if self.session is not None:
            self.session.settle()

    def settle_later(self) -> None:
        """The open session's work left for the time between steps, in the server's next gap."""
        if self.session is not None:
            self.hub.settle_later(self.session)

    def watchdog_in(self) -> float | None:
        """Seconds until the open session's watchdog is due (None: not armed)."""
        due = self.session.watchdog_due() if self.session is not None else None
        return None if due is None else max(0.0, due - self.hub.clock())

    def hangup(self, outcome: str = "disconnected") -> None:
        """The connection is gone: an open session ends with ``outcome``."""
        if self.session is not None and not self.session.closed:
            self.session.close(outcome)
            self.session = None
            self.hub.closed()


def check_bind(host: str, token_file: Path | None) -> str | None:
    """The token a bind needs: none on a loopback address; elsewhere the content of --token-file (a UsageError without one)."""
    loopback = host == "localhost"
    with contextlib.suppress(ValueError):
        loopback = loopback or ipaddress.ip_address(host).is_loopback
    if token_file is None:
        if not loopback:
            raise UsageError(f"--host {host} is not a loopback address: anyone who can reach it could drive the robot; "
                             "fix: give --token-file FILE (a secret of 16+ characters), or serve on 127.0.0.1")
        return None
    try:
        token = token_file.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"--token-file {token_file}: cannot read it ({exc}); fix: give a readable text file") from None
    if len(token) < 16 or not token.isprintable() or " " in token:
        raise UsageError(f"--token-file {token_file} holds {len(token)} characters; expected one secret of 16 or more printable "
                         "characters without spaces; fix: e.g. python -c 'import secrets; print(secrets.token_hex(16))' > FILE")
    return token


async def _serve_websocket(hub: Hub, host: str, port: int, token: str | None, stop: threading.Event,
                           announce: Callable[[str], None]) -> None:
    from websockets.asyncio.server import ServerConnection, serve
    from websockets.exceptions import ConnectionClosed
    from websockets.http11 import Request, Response

    def authorize(connection: ServerConnection, request: Request) -> Response | None:
        given = request.headers.get("Authorization", "")
        if token is None or hmac.compare_digest(given.encode(), f"Bearer {token}".encode()):
            return None
        return connection.respond(HTTPStatus.UNAUTHORIZED, "unauthorized: missing or wrong token (Authorization: Bearer TOKEN)\n")

    finished = asyncio.Event()  # set once max_sessions have ended and the reply that ended the last one has gone out

    async def handler(ws: ServerConnection) -> None:
        talk, binary = Conversation(hub), True
        try:
            while True:
                wait = talk.watchdog_in()
                try:
                    raw = await (ws.recv() if wait is None else asyncio.wait_for(ws.recv(), wait))
                except TimeoutError:
                    if talk.session is not None and talk.watchdog_in() == 0.0:
                        await ws.send(encode(talk.session.watchdog(), binary=binary))  # in the encoding the client speaks
                    continue
                binary, received = isinstance(raw, bytes), time.perf_counter()
                reply = await asyncio.to_thread(talk.answer, raw, received)  # compute_ms counts the wait for a thread
                await ws.send(encode(reply, binary=binary))
                talk.settle_later()
                if hub.done.is_set():
                    finished.set()
        except ConnectionClosed:
            pass
        finally:
            await asyncio.to_thread(talk.hangup)
            if hub.done.is_set():
                finished.set()

    async with serve(handler, host, port, max_size=HARD_CAP, compression=None, process_request=authorize) as server:
        bound = server.sockets[0].getsockname()[1] if server.sockets else port
        announce(f"ws://{host}:{bound}")
        while not (stop.is_set() or finished.is_set()):
            await asyncio.sleep(0.05)


def run_websocket(hub: Hub, host: str, port: int, token: str | None, stop: threading.Event,
                  announce: Callable[[str], None]) -> None:
    """Serve WebSocket connections until ``stop`` is set or max_sessions have ended (``announce`` gets the URL once bound)."""
    try:
        asyncio.run(_serve_websocket(hub, host, port, token, stop, announce))
    except OSError as exc:
        raise UsageError(f"cannot listen on {host}:{port}: {exc.strerror or exc}; fix: another --port, or stop what uses it") from None


def run_stdio(hub: Hub, stdin: IO[bytes], stdout: IO[str]) -> None:
    """One conversation of JSON lines: a message per line in, a reply per line out, until end of input or max_sessions."""
    talk = Conversation(hub)
    try:
        for line in bounded_lines(stdin, hub.limit):
            if line is None:
                reply = ProtocolError("too_large", f"line longer than the limit of {hub.limit} bytes; fix: one message per line").reply()
            else:
                try:
                    reply = talk.answer(line.decode("utf-8"))
                except UnicodeDecodeError:
                    reply = ProtocolError("bad_encoding", "line is not UTF-8 text; fix: JSON lines").reply()
            stdout.write(str(encode(reply, binary=False)) + "\n")
            stdout.flush()
            talk.settle()
            if hub.done.is_set():
                break
    finally:
        talk.hangup()


def bounded_lines(stream: IO[bytes], limit: int) -> Any:
    """Lines of at most ``limit`` bytes (newline stripped, blank ones skipped); None in place of each longer one, which is skipped."""
    while True:
        line = stream.readline(limit + 1)
        if not line:
            return
        if len(line) > limit and not line.endswith(b"\n"):
            while line and not line.endswith(b"\n"):
                line = stream.readline(limit + 1)
            yield None
            continue
        line = line.rstrip(b"\r\n")
        if line.strip():
            yield line
