"""The live commands of `midle`: ``serve`` (a policy's robot for people, over WebSocket, stdio or ROS 2) and ``drive``.

Registered at the top level of the `midle` app (``app.add_typer(live_app)``); each parses its
options and calls ``midle_cli.serve``. docs/commands/serve.md and drive.md describe them.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from midle_cli.cli_common import JsonOpt, StoreOpt, emit, open_store
from midle_cli.cli_common import errors as _errors
from midle_cli.errors import UsageError, install_extra

live_app = typer.Typer()


def _check_extra() -> None:
    """The serve extra's libraries, or a UsageError saying how to add them."""
    import importlib.util

    missing = [name for name in ("websockets", "msgpack") if importlib.util.find_spec(name) is None]
    if missing:
        raise UsageError(f"the live commands need {' and '.join(missing)}; fix: {install_extra('serve')}")


def _pairs(items: list[str] | None, option: str) -> dict[str, str]:
    """KEY=VALUE options as a map; a UsageError names one without '='."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"{option} {item}: expected ROLE=NAME, e.g. {option} human=/teleop/cmd_vel")
        out[key] = value
    return out


@live_app.command()
@_errors
def serve(
    policy: str = typer.Option(None, "--policy", help="policy artifact (planner or PPO; not an oracle) [default: latest]."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; anything but loopback needs --token-file."),
    port: int = typer.Option(8765, "--port", help="WebSocket port (0: any free port, printed on stderr)."),
    stdio: bool = typer.Option(False, "--stdio", help="One session over JSON lines on stdin/stdout instead of WebSocket."),
    ros2: bool = typer.Option(False, "--ros2", help="Carry one session over ROS 2 topics (Zenoh, CDR) instead of WebSocket."),
    token_file: Path = typer.Option(None, "--token-file", readable=False, help="File holding the token clients must send."),
    max_sessions: int = typer.Option(None, "--max-sessions", help="Stop (and publish) after this many sessions have ended."),
    max_message_bytes: int = typer.Option(65536, "--max-message-bytes", help="Largest message taken; longer ones get too_large."),
    recover: bool = typer.Option(False, "--recover", help="Publish the sessions of runs a killed server left, then exit."),
    participant: str = typer.Option("ros2", "--participant", help="--ros2: the session's participant id."),
    condition: str = typer.Option("", "--condition", help="--ros2: the session's study condition."),
    warm_iterations: int = typer.Option(None, "--warm-iterations", help="A planner's iterations per step after a session's first, "
                                        "searched between steps [default: 2 where its teach.mpc sets none; 0: the policy's own]."),
    ros_domain: int = typer.Option(0, "--ros-domain", help="--ros2: ROS_DOMAIN_ID of the key expressions."),
    ros_topic: list[str] = typer.Option(None, "--ros-topic", help="--ros2: ROLE=NAME (human, state, control, correction, command)."),
    zenoh_listen: list[str] = typer.Option(None, "--zenoh-listen", help="--ros2: Zenoh endpoint to listen on (repeatable)."),
    zenoh_connect: list[str] = typer.Option(None, "--zenoh-connect", help="--ros2: Zenoh endpoint to connect to [default: tcp/localhost:7447]."),
    zenoh_config: Path = typer.Option(None, "--zenoh-config", readable=False, help="--ros2: a Zenoh JSON5 configuration file."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Run a policy's robot for people, live: each session's belief follows the person; sessions are published as demos.

    Example: midle serve --policy latest   |   midle serve --stdio < steps.jsonl   |   midle serve --recover
    """
    _check_extra()
    from midle_cli.serve import service

    st = open_store(store)
    if recover:
        found = [r.as_json() for r in service.recover(st)]
        emit({"recovered": found}, as_json, "\n".join(f"recovered demos {r['artifact']['id']} ({r['frames']} frames)" for r in found)
             or "no run to recover")
        return
    ros = {"domain": ros_domain, "topics": _pairs(ros_topic, "--ros-topic"), "listen": zenoh_listen, "connect": zenoh_connect,
           "config_file": zenoh_config} if ros2 else None
    request = service.ServeRequest(policy, host, port, stdio, ros, token_file, max_sessions, max_message_bytes, participant, condition,
                                   warm_iterations)
    out = service.serve(st, request, lambda where: typer.echo(f"midle serve: serving {where}", err=True))
    demos = out["demos"]
    text = f"run {out['run']}: {out['sessions']} session(s); " + (f"published demos {demos['artifact']['id']} "
                                                                  f"({demos['episodes']} episodes, {demos['frames']} frames)" if demos else
                                                                  "no complete frame to publish")
    if stdio:  # stdout carries the protocol's replies: the run's summary goes to stderr
        typer.echo(json.dumps(out, sort_keys=True) if as_json else text, err=True)
    else:
        emit(out, as_json, text)


@live_app.command()
@_errors
def drive(
    url: str = typer.Option("ws://127.0.0.1:8765", "--url", help="The server's WebSocket URL."),
    sessions: int = typer.Option(3, "--sessions", help="Sessions to play, one after another."),
    seed: int = typer.Option(0, "--seed", help="Session i draws from seed + i, as simulate --policy --episodes 1 --seed seed + i."),
    learner: str = typer.Option(None, "--learner", help="The simulated participant's learner [default: the task's]."),
    set_: list[str] = typer.Option(None, "--set", help="learner.KEY=VALUE (repeatable), e.g. learner.eta=2.0."),
    steps: int = typer.Option(None, "--steps", help="Steps per session [default: the task's]."),
    participant: str = typer.Option("sim", "--participant", help="Participant ids are PREFIX-<seed>."),
    condition: str = typer.Option("", "--condition", help="The sessions' study condition."),
    realtime: bool = typer.Option(False, "--realtime", help="One step per task.dt, as a person would (default: as fast as answered)."),
    token_file: Path = typer.Option(None, "--token-file", readable=False, help="File holding the server's token."),
    encoding: str = typer.Option("msgpack", "--encoding", help="msgpack or json frames."),
    as_json: bool = JsonOpt,
) -> None:
    """Play live sessions as a simulated participant against `midle serve` (for tests and demos).

    Example: midle drive --url ws://127.0.0.1:8765 --sessions 3 --seed 0
    """
    _check_extra()
    from midle_cli.serve import drive as player

    token = player.read_token(token_file)
    played = player.drive(url, sessions=sessions, seed=seed, learner=learner, sets=set_, steps=steps, participant=participant,
                          condition=condition, realtime=realtime, token=token, encoding=encoding)
    summaries = [p.summary() for p in played]
    emit({"sessions": summaries}, as_json, "\n".join(f"session {s['session']}: {s['frames']} frames, compute p50 "
         f"{s['compute_ms_p50']:.2f} ms, theta {[round(v, 3) for v in s['theta_final']]}" for s in summaries))
