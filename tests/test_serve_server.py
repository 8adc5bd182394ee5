"""`midle serve`'s transports: bad messages over WebSocket, tokens and binds, and --stdio."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from live_data import LiveStore, serving
from websockets.exceptions import ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

from midle_cli.artifacts import Store
from midle_cli.client import Client, ServerError
from midle_cli.errors import UsageError
from midle_cli.serve.server import HARD_CAP, bounded_lines, check_bind

TOKEN = "0123456789abcdef0123"


def raw_client(url: str, **kwargs: Any) -> Any:
    return connect(url, compression=None, max_size=2**25, legacy=True, **kwargs)


def ask(ws: Any, message: Any) -> dict[str, Any]:
    ws.send(message if isinstance(message, (bytes, str)) else msgpack.packb(message, use_bin_type=True))
    reply = ws.recv(timeout=60)
    return dict(msgpack.unpackb(reply, raw=False) if isinstance(reply, bytes) else json.loads(reply))


def test_bad_messages_over_websocket_get_their_answer_and_the_session_and_server_go_on(live_store: LiveStore) -> None:
    with serving(Store(live_store.root), policy=live_store.ppo) as (url, stop, outcome):
        ws = raw_client(url)
        assert ask(ws, {"type": "hello", "participant": "p1"})["type"] == "ready"
        step = {"type": "step", "t": 0, "x": [0.4, 0.0], "u_h": [0.1]}
        assert ask(ws, {**step, "x": [0.4]})["code"] == "bad_shape"
        assert ask(ws, json.dumps({**step, "u_h": [float("nan")]}))["code"] == "non_finite"  # JSON NaN, in a text frame
        big = ask(ws, b"\x00" * (10 * 2**20))  # a 10 MB frame
        assert big["code"] == "too_large" and not big["fatal"]
        assert ask(ws, step)["type"] == "action"  # the session went on at the same step
        ws.send(b"\x00" * (HARD_CAP + 1))  # past what the server reads at all: the connection closes with 1009
        with pytest.raises(ConnectionClosedError) as closed:
            ws.recv(timeout=60)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        with Client(url) as client:  # the server goes on
            assert client.hello("p2")["type"] == "ready"
            with pytest.raises(ServerError, match="bad_state: step t=3 out of order"):
                client.t = 3
                client.step([0.4, 0.0], [0.1])
        stop.set()
        result = outcome.get(timeout=120)
    assert result["sessions"] == 2  # both ended as their connections did; neither has a step with a next state
    assert result["demos"] is None


def test_a_token_is_required_once_given_and_a_wrong_one_is_refused_at_the_handshake(live_store: LiveStore, tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    with serving(Store(live_store.root), policy=live_store.ppo, token_file=token_file) as (url, _, _):
        for headers in (None, {"Authorization": "Bearer wrong-token-0000000"}, {"Authorization": TOKEN}):
            with pytest.raises(InvalidStatus) as refused:
                raw_client(url, additional_headers=headers)
            assert refused.value.response.status_code == 401
        with Client(url, token=TOKEN) as client:
            assert client.describe()["type"] == "description"


def test_binding_beyond_loopback_needs_a_good_token_file(tmp_path: Path, cli: Any, live_store: LiveStore) -> None:
    assert check_bind("127.0.0.1", None) is None and check_bind("::1", None) is None and check_bind("localhost", None) is None
    with pytest.raises(UsageError, match=r"--host 0.0.0.0 is not a loopback address.*fix: give --token-file"):
        check_bind("0.0.0.0", None)
    short = tmp_path / "short"
    short.write_text("abc")
    with pytest.raises(UsageError, match=r"holds 3 characters; expected one secret of 16 or more"):
        check_bind("0.0.0.0", short)
    good = tmp_path / "good"
    good.write_text(TOKEN)
    assert check_bind("0.0.0.0", good) == TOKEN
    result = cli("serve", "--policy", live_store.ppo, "--host", "0.0.0.0", "--store", str(live_store.root))
    assert result.exit_code == 2 and "is not a loopback address" in result.stderr and "Traceback" not in result.stderr
    assert not (live_store.root / "live").exists() or not any((live_store.root / "live").iterdir())  # refused before any run began


def test_stdio_serves_json_lines_and_publishes_the_session(live_store: LiveStore, cli: Any) -> None:
    lines = [{"type": "describe"}, {"type": "hello", "participant": "p9", "condition": "c"}]
    lines += [{"type": "step", "t": t, "x": [0.4 - 0.02 * t, 0.0], "u_h": [0.1]} for t in range(4)]
    text = "\n".join(json.dumps(m) for m in lines) + "\n" + "{\n" + "x" * 70_000 + "\n" + json.dumps({"type": "end", "x": [0.3, 0.0]}) + "\n"
    result = CliInput(cli)("serve", "--stdio", "--policy", live_store.ppo, "--store", str(live_store.root), "--json", stdin=text)
    assert result.exit_code == 0, result.stderr
    replies = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["type"] for r in replies] == ["description", "ready", "action", "action", "action", "action", "error", "error", "ended"]
    assert [r["code"] for r in replies if r["type"] == "error"] == ["bad_encoding", "too_large"]
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert summary["demos"]["frames"] == 4 and summary["sessions"] == 1


class CliInput:
    """The cli fixture with bytes on stdin."""

    def __init__(self, cli: Any):
        self.cli = cli

    def __call__(self, *args: str, stdin: str) -> Any:
        from typer.testing import CliRunner

        from midle_cli.cli import app

        return CliRunner().invoke(app, list(args), input=stdin.encode(), catch_exceptions=False)


def test_lines_longer_than_the_limit_are_skipped_whole() -> None:
    import io

    stream = io.BytesIO(b"short\n" + b"y" * 50 + b"\n\n" + b"z" * 5 + b"\nlast")
    assert list(bounded_lines(stream, 10)) == [b"short", None, b"zzzzz", b"last"]


def test_the_watchdog_sends_its_notice_when_no_step_comes_and_marks_the_late_step(live_store: LiveStore) -> None:
    import queue
    import threading

    from midle_cli.serve.robot import load_policy
    from midle_cli.serve.server import Hub, run_websocket

    store = Store(live_store.root)
    now = [0.0]
    hub = Hub(store, load_policy(store, live_store.ppo), clock=lambda: now[0])
    urls: queue.Queue[str] = queue.Queue()
    stop = threading.Event()
    thread = threading.Thread(target=run_websocket, args=(hub, "127.0.0.1", 0, None, stop, urls.put), daemon=True)
    thread.start()
    try:
        ws = raw_client(urls.get(timeout=60))
        ask(ws, {"type": "hello", "participant": "p1"})
        assert ask(ws, {"type": "step", "t": 0, "x": [0.4, 0.0], "u_h": [0.1]})["watchdog"] is False
        now[0] += 10 * hub.policy.task.dt  # no step for 10 dt, by the server's clock
        notice = msgpack.unpackb(ws.recv(timeout=60), raw=False)
        assert notice["type"] == "watchdog" and notice["t"] == 1 and "no step within 2 x dt" in notice["message"]
        late = ask(ws, {"type": "step", "t": 1, "x": [0.38, 0.0], "u_h": [0.1]})
        assert late["watchdog"] is True and np.frombuffer(late["a"]["data"], "<f8").tolist() == [0.0]
        ws.close()
    finally:
        stop.set()
        thread.join(timeout=60)
        hub.release()


def test_drive_plays_sessions_from_the_command_line_and_names_a_server_it_cannot_reach(live_store: LiveStore, cli: Any) -> None:
    with serving(Store(live_store.root), policy=live_store.ppo, max_sessions=2) as (url, _, outcome):
        result = cli("drive", "--url", url, "--sessions", "2", "--seed", "5", "--steps", "4", "--encoding", "json", "--json")
        assert result.exit_code == 0, result.stderr
        assert outcome.get(timeout=120)["demos"]["frames"] == 8
    sessions = json.loads(result.stdout)["sessions"]
    assert [(s["participant"], s["seed"], s["frames"]) for s in sessions] == [("sim-5", 5, 4), ("sim-6", 6, 4)]
    gone = cli("drive", "--url", url, "--sessions", "1")
    assert gone.exit_code == 2 and f"cannot connect to {url}" in gone.stderr and "start `midle serve` there" in gone.stderr
    from midle_cli.serve.drive import learner_settings
    from midle_cli.tasks.lunar_lander import LunarLander

    assert learner_settings(LunarLander(), "threshold", ["learner.epsilon=0.01"]).epsilon == 0.01
    with pytest.raises(UsageError, match=r"--set learner.speed=2: expected learner.KEY=VALUE with KEY one of epsilon, eta"):
        learner_settings(LunarLander(), None, ["learner.speed=2"])


def test_a_port_in_use_is_a_usage_error(live_store: LiveStore) -> None:
    import socket
    import threading

    from midle_cli.serve.robot import load_policy
    from midle_cli.serve.server import Hub, run_websocket

    store = Store(live_store.root)
    hub = Hub(store, load_policy(store, live_store.ppo))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(UsageError, match=rf"cannot listen on 127.0.0.1:{port}: .*fix: another --port"):
            run_websocket(hub, "127.0.0.1", port, None, threading.Event(), lambda url: None)
    hub.release()


def test_the_protocol_page_lists_every_error_code_and_message() -> None:
    from midle_cli.serve.protocol import CODES, FIELDS

    page = (Path(__file__).resolve().parents[1] / "docs" / "live.md").read_text()
    errors = page.split("### Error replies", 1)[1].split("\n## ", 1)[0]
    assert [code for code in CODES if f"| `{code}` |" not in errors] == []
    messages = page.split("### Messages", 1)[1].split("### Error replies", 1)[0]
    for kind, fields in FIELDS.items():
        row = next(line for line in messages.splitlines() if line.startswith("| `") and f"`{kind}`" in line.split("|")[1])
        assert all(f"`{f}`" in row for f in fields - {"type"}), (kind, row)
