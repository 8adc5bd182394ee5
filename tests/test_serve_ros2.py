"""`midle serve --ros2`: a second Zenoh session, as a ROS 2 node on rmw_zenoh would, publishes CDR and decodes the bridge's."""

from __future__ import annotations

import queue
import socket
import struct
import time
from typing import Any

import numpy as np
import pytest
from live_data import LiveStore, serving

from midle_cli.artifacts import Store
from midle_cli.serve.protocol import Control, Hello, Step
from midle_cli.serve.robot import load_policy
from midle_cli.serve.session import Session

zenoh = pytest.importorskip("zenoh", reason="the ros2 extra (make test installs it)")
rosbags = pytest.importorskip("rosbags.typesys")

TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"  # as ROS 2 Jazzy's rosbag2 records them
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"   # (data/examples/rosbag/*/metadata.yaml)
STRING = "std_msgs/msg/String"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def peer(connect: str) -> Any:
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", f'["{connect}"]')
    return zenoh.open(config)


class Node:
    """The test's ROS 2 side: publishers of the person's command, the state and control, subscribers of the bridge's two topics."""

    def __init__(self, session: Any, domain: int):
        self.types = rosbags.get_typestore(rosbags.Stores.ROS2_JAZZY)
        string_hash = self.types.hash_rihs01(STRING)
        self.received: queue.Queue[tuple[str, bytes, bytes | None]] = queue.Queue()
        for topic in ("midle/correction", "midle/cmd_vel"):
            session.declare_subscriber(f"{domain}/{topic}/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}", self._keep)
        self.human = session.declare_publisher(f"{domain}/teleop/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}")
        self.state = session.declare_publisher(f"{domain}/midle/state/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}")
        self.control = session.declare_publisher(f"{domain}/midle/control/std_msgs::msg::dds_::String_/{string_hash}")

    def _keep(self, sample: Any) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        self.received.put((str(sample.key_expr).split("/")[2], sample.payload.to_bytes(), attachment))

    def matched(self, seconds: float = 30.0) -> None:
        deadline = time.monotonic() + seconds
        while not all(p.matching_status.matching for p in (self.human, self.state, self.control)):
            assert time.monotonic() < deadline, "the bridge's subscribers never appeared"
            time.sleep(0.02)

    def send_state(self, x: list[float]) -> None:
        T = self.types.types
        header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="world")
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x[0], y=x[1], z=0.0),
                                          orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        message = T["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)
        self.state.put(bytes(self.types.serialize_cdr(message, "geometry_msgs/msg/PoseStamped")))

    def send_command(self, u: float) -> None:
        T = self.types.types
        v3 = T["geometry_msgs/msg/Vector3"]
        message = T["geometry_msgs/msg/Twist"](linear=v3(x=u, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0))
        self.human.put(bytes(self.types.serialize_cdr(message, "geometry_msgs/msg/Twist")))

    def answer(self) -> dict[str, tuple[float, bytes | None]]:
        """The correction and the executed command the bridge published for one step, decoded from CDR."""
        out = {}
        while len(out) < 2:
            topic, payload, attachment = self.received.get(timeout=60)
            twist = self.types.deserialize_cdr(payload, "geometry_msgs/msg/Twist")
            assert twist.linear.y == 0.0 and twist.linear.z == 0.0 and twist.angular.x == 0.0
            out[topic] = (twist.linear.x, attachment)
        return out


def test_the_ros2_bridge_speaks_cdr_on_rmw_zenoh_key_expressions(live_store: LiveStore) -> None:
    port, store = free_port(), Store(live_store.root)
    ros = {"domain": 7, "listen": [f"tcp/127.0.0.1:{port}"], "connect": [], "topics": {"human": "/teleop/cmd_vel"}}
    reference = Session(load_policy(store, live_store.ppo), Hello("r1", "active-teaching"), "ref")
    with serving(store, policy=live_store.ppo, ros2=ros, participant="r1", condition="active-teaching") as (keys, stop, outcome):
        assert f"human=7/teleop/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}" in keys
        session = peer(f"tcp/127.0.0.1:{port}")
        try:
            node = Node(session, 7)
            node.matched()
            states, commands = [[0.4, 0.0], [0.37, -0.1], [0.33, -0.15]], [0.1, -0.2, 0.05]
            sequences = []
            for t, (x, u_h) in enumerate(zip(states, commands)):
                node.send_state(x)
                node.send_command(u_h)
                got = node.answer()
                want = reference.step(Step(t, np.array(x), np.array([u_h])))
                assert got["correction"][0] == pytest.approx(float(want["a"][0]), abs=1e-12)
                assert got["cmd_vel"][0] == pytest.approx(float(want["u"][0]), abs=1e-12)
                for _, attachment in got.values():
                    assert attachment is not None and len(attachment) == 33 and attachment[16] == 16  # seq, time, gid of 16 bytes
                    sequences.append(struct.unpack("<q", attachment[:8])[0])
            assert sorted(sequences) == list(range(1, 7))
            node.control.put(bytes(node.types.serialize_cdr(node.types.types[STRING](data="pause"), STRING)))
            reference.control("pause")
            node.send_state([0.3, -0.1])
            node.send_command(0.2)
            paused = node.answer()
            assert paused["correction"][0] == 0.0 and paused["cmd_vel"][0] == 0.2  # paused: the person's command alone
            reference.handle(Control("resume"))
        finally:
            session.close()
        stop.set()
        result = outcome.get(timeout=120)
    assert result["sessions"] == 1 and result["demos"]["frames"] == 4  # the end at the last state completes the last frame
