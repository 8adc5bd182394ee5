"""`midle serve --ros2`: one session carried over Zenoh as ROS 2 topics, without a ROS install (the ``ros2`` extra).

The bridge subscribes to the person's command (``geometry_msgs/msg/Twist``, ``linear`` holding
uH), the robot's state (``geometry_msgs/msg/PoseStamped``, ``pose.position`` holding x) and a
control topic (``std_msgs/msg/String``: pause, resume, stop), and publishes the robot's
correction a_t and the executed command uH_t + alpha a_t (both ``Twist``). Every command message
is one step, taken at the latest state. Payloads are CDR, encoded and decoded by ``rosbags``;
the key expressions are those of ROS 2's Zenoh middleware (rmw_zenoh):
``<domain>/<topic without its leading slash>/<package>::msg::dds_::<Type>_/<RIHS01 type hash>``,
and each publication carries rmw_zenoh's attachment (sequence number, source timestamp, a
16-byte publisher id), so ROS 2 nodes on rmw_zenoh read them as topics.
"""

from __future__ import annotations

import contextlib
import queue
import secrets
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from midle_cli.errors import UsageError, install_extra, require
from midle_cli.serve.server import Conversation, Hub

TYPES = {"human": "geometry_msgs/msg/Twist", "state": "geometry_msgs/msg/PoseStamped", "control": "std_msgs/msg/String",
         "correction": "geometry_msgs/msg/Twist", "command": "geometry_msgs/msg/Twist"}
"""The message type of each topic role."""
TOPICS = {"human": "/midle/human_cmd", "state": "/midle/state", "control": "/midle/control", "correction": "/midle/correction",
          "command": "/midle/cmd_vel"}
"""Default topic names by role (--ros-topic ROLE=NAME changes one)."""
ROUTER = "tcp/localhost:7447"
"""Where rmw_zenoh's router listens by default: the bridge connects there unless told otherwise."""


def dds_type(ros_type: str) -> str:
    """The DDS-mangled type name in a key expression: geometry_msgs/msg/Twist -> geometry_msgs::msg::dds_::Twist_."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@dataclass(frozen=True)
class Ros2Settings:
    """The bridge's domain, topic names and Zenoh endpoints."""

    domain: int = 0
    topics: dict[str, str] = field(default_factory=lambda: dict(TOPICS))
    listen: tuple[str, ...] = ()  # Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7448
    connect: tuple[str, ...] = (ROUTER,)  # Zenoh endpoints to connect to (rmw_zenoh's router by default)
    multicast: bool = False  # Zenoh multicast scouting (off: no traffic beyond the endpoints given)
    config_file: Path | None = None  # a Zenoh JSON5 configuration, used instead of the endpoints above

    @classmethod
    def of(cls, values: dict[str, Any]) -> Ros2Settings:
        """Settings from the command's options; a UsageError names a bad topic role, name or domain."""
        topics = dict(TOPICS)
        for role, name in dict(values.get("topics") or {}).items():
            if role not in TOPICS:
                raise UsageError(f"--ros-topic {role}={name}: unknown role '{role}'; roles: {', '.join(TOPICS)}")
            if not name.startswith("/") or not all(part and (part[0].isalpha() or part[0] == "_") and all(c.isalnum() or c == "_" for c in part)
                                                   for part in name[1:].split("/")):
                raise UsageError(f"--ros-topic {role}={name}: not a ROS 2 topic name; fix: e.g. {role}={TOPICS[role]}")
            topics[role] = name
        domain = int(values.get("domain", 0))
        require(0 <= domain <= 232, "--ros-domain", "0 to 232 (ROS_DOMAIN_ID)", domain)
        connect = tuple(values.get("connect") or ()) or (() if values.get("listen") else (ROUTER,))
        return cls(domain, topics, tuple(values.get("listen") or ()), connect, bool(values.get("multicast", False)),
                   values.get("config_file"))

    def key(self, role: str, type_hash: str) -> str:
        """The key expression of a role's topic."""
        return f"{self.domain}/{self.topics[role].strip('/')}/{dds_type(TYPES[role])}/{type_hash}"


class Codec:
    """CDR bytes of the bridge's messages, through rosbags' serialiser (the ROS 2 Jazzy message definitions)."""

    def __init__(self) -> None:
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise UsageError(f"--ros2 needs rosbags; fix: {install_extra('ros2')}") from None
        self.store = get_typestore(Stores.ROS2_JAZZY)

    def type_hash(self, role: str) -> str:
        """The RIHS01 hash of a role's message type (what rmw_zenoh puts in the key expression)."""
        return str(self.store.hash_rihs01(TYPES[role]))

    def twist(self, linear: np.ndarray) -> bytes:
        """A Twist whose linear part holds the vector (up to 3 entries, the rest 0)."""
        Twist, Vector3 = self.store.types["geometry_msgs/msg/Twist"], self.store.types["geometry_msgs/msg/Vector3"]
        v = np.zeros(3)
        v[: linear.size] = linear
        message = Twist(linear=Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2])), angular=Vector3(x=0.0, y=0.0, z=0.0))
        return bytes(self.store.serialize_cdr(message, TYPES["human"]))

    def read(self, role: str, payload: bytes) -> Any:
        """The message a payload holds; a ValueError when it is not that type's CDR."""
        try:
            return self.store.deserialize_cdr(payload, TYPES[role])
        except Exception as exc:  # noqa: BLE001 - rosbags signals a malformed payload with many exception types
            raise ValueError(f"not a {TYPES[role]} in CDR ({type(exc).__name__})") from None


def attachment(sequence: int, gid: bytes) -> bytes:
    """rmw_zenoh's publication attachment: int64 sequence number, int64 source time (ns), the publisher's 16-byte gid."""
    return struct.pack("<qqB", sequence, time.time_ns(), len(gid)) + gid


def _config(settings: Ros2Settings) -> Any:
    import zenoh

    if settings.config_file is not None:
        return zenoh.Config.from_file(str(settings.config_file))
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "true" if settings.multicast else "false")
    config.insert_json5("listen/endpoints", "[" + ",".join(f'"{e}"' for e in settings.listen) + "]")
    config.insert_json5("connect/endpoints", "[" + ",".join(f'"{e}"' for e in settings.connect) + "]")
    return config


def run_ros2(hub: Hub, settings: Ros2Settings, participant: str, condition: str, stop: threading.Event,
             announce: Callable[[str], None]) -> None:
    """Bridge one session until ``stop`` is set (or max_sessions have ended)."""
    try:
        import zenoh
    except ImportError:
        raise UsageError(f"--ros2 needs eclipse-zenoh; fix: {install_extra('ros2')}") from None
    n, m = hub.dims.n, hub.dims.m
    if n > 3 or m > 3:
        raise UsageError(f"--ros2 carries the state in PoseStamped.pose.position and commands in Twist.linear (3 entries each); "
                         f"task {hub.policy.task.name} has {n} states and {m} commands")
    codec = Codec()
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=1000)
    try:
        session = zenoh.open(_config(settings))
    except Exception as exc:  # noqa: BLE001 - zenoh reports a bad configuration or endpoint as a generic error
        raise UsageError(f"--ros2: cannot open the Zenoh session ({exc}); fix: check --zenoh-listen/--zenoh-connect/--zenoh-config") from None
    bridge = _Bridge(hub, codec, settings, session, participant, condition)
    try:
        for role in ("human", "state", "control"):
            # called in zenoh's own thread (not one thread per subscriber), so a state and the command after it arrive in order
            session.declare_subscriber(settings.key(role, codec.type_hash(role)), zenoh.handlers.Callback(_receiver(inbox, role), indirect=False))
        announce(" ".join(f"{r}={settings.key(r, codec.type_hash(r))}" for r in TOPICS))
        while not (stop.is_set() or hub.done.is_set()):
            try:
                role, payload = inbox.get(timeout=0.02)
            except queue.Empty:
                bridge.watchdog()
                continue
            bridge.take(role, payload)
    finally:
        bridge.finish()
        session.close()


def _receiver(inbox: queue.Queue[tuple[str, bytes]], role: str) -> Callable[[Any], None]:
    """Zenoh's callback for a role's topic: hand the payload to the bridge's thread (dropped, not blocking, when 1000 wait)."""

    def put(sample: Any) -> None:
        with contextlib.suppress(queue.Full):
            inbox.put_nowait((role, sample.payload.to_bytes()))

    return put


class _Bridge:
    """The bridge's state: the latest state, the session's conversation and the publishers."""

    def __init__(self, hub: Hub, codec: Codec, settings: Ros2Settings, session: Any, participant: str, condition: str):
        self.hub, self.codec, self.talk = hub, codec, Conversation(hub)
        self.publishers = {r: session.declare_publisher(settings.key(r, codec.type_hash(r))) for r in ("correction", "command")}
        self.gid, self.sequence = secrets.token_bytes(16), 0
        self.hello = {"type": "hello", "participant": participant, "condition": condition}
        self.x: list[float] | None = None
        self.warnings: deque[str] = deque(maxlen=100)  # the latest messages that could not be taken, for the run's summary

    def take(self, role: str, payload: bytes) -> None:
        """One message from ROS: a state to keep, a command to answer, or a control."""
        try:
            message = self.codec.read(role, payload)
        except ValueError as exc:
            self.warnings.append(f"{role}: {exc}")
            return
        if role == "state":
            p = message.pose.position
            self.x = [p.x, p.y, p.z][: self.hub.dims.n]
        elif role == "control":
            self._ask({"type": str(message.data).strip().lower()})
        elif self.x is not None:
            self._step([message.linear.x, message.linear.y, message.linear.z][: self.hub.dims.m])

    def _step(self, u_h: list[float]) -> None:
        if self.talk.session is None:
            self._ask(self.hello)
        session = self.talk.session
        reply = self._ask({"type": "step", "t": session.t if session else 0, "x": self.x, "u_h": u_h})
        if reply.get("type") == "action":
            self._publish(np.asarray(reply["a"]), np.asarray(reply["u"]))
            self.talk.settle()

    def _ask(self, message: dict[str, Any]) -> dict[str, Any]:
        import json

        reply = self.talk.answer(json.dumps(message))
        if reply.get("type") == "error":
            self.warnings.append(f"{reply['code']}: {reply['message']}")
        return reply

    def _publish(self, a: np.ndarray, u: np.ndarray | None) -> None:
        for role, value in (("correction", a), ("command", u)):
            if value is not None:
                self.sequence += 1
                self.publishers[role].put(self.codec.twist(value), attachment=attachment(self.sequence, self.gid))

    def watchdog(self) -> None:
        """No command within 2 dt: publish a zero correction once."""
        if self.talk.session is not None and self.talk.watchdog_in() == 0.0:
            self.talk.session.watchdog()
            self._publish(np.zeros(self.hub.dims.m), None)

    def finish(self) -> None:
        """End the open session at the latest state."""
        if self.talk.session is not None and not self.talk.session.closed:
            self._ask({"type": "end", "x": self.x})
        self.talk.hangup()
