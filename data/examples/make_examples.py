"""Write the example teleoperation logs of data/examples/, one small log per format.

Every log records the same kind of session: a person steers the arm's end effector around the
robot-arm task's diamond of goals with velocity commands, under shared control with a robot
that perturbs the command (u = 0.5 uR + 0.5 uH), on an arm whose motor lags along x
(x' = x + 0.4 (u - sign(x - g) w) per 0.2 s step, w = (-0.15, 0, 0)). The loggers record at
20-50 Hz with the quirks real rigs have: jittered and duplicated epoch timestamps, a row logged
late, a NaN, an empty cell, a truncated last line; topics at different rates; recorded
simulator states with a model file whose meshes live on the recording machine.

Run from the repository root (needs the hdf5, ros and mcap extras):
    .venv/bin/python data/examples/make_examples.py
"""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GOALS = np.array([[0.65, 0.0, 0.2], [0.5, 0.15, 0.2], [0.35, 0.0, 0.2], [0.5, -0.15, 0.2]])
W = np.array([-0.15, 0.0, 0.0])
EPOCH_MS = 1_714_000_000_000


def session(rng: np.random.Generator, seconds: float, rate: float) -> dict[str, np.ndarray]:
    """One teleoperation session sampled at `rate`: times (s), x, goal, uH (5 Hz decisions), uR, u."""
    n = int(seconds * rate)
    x = np.array([0.5, 0.0, 0.2]) + rng.uniform(-0.05, 0.05, 3) * [1, 1, 0]
    phase, hold = 0, int(rate / 5)
    out = {k: np.zeros((n, 3)) for k in ("x", "goal", "u_h", "u_r", "u")}
    u_h = u_r = np.zeros(3)
    for i in range(n):
        goal = GOALS[phase]
        if i % hold == 0:  # the person decides 5 times a second
            u_h = np.clip(1.2 * (goal - x), -0.3, 0.3) + rng.normal(0, 0.02, 3)
            u_r = u_h + rng.normal(0, 0.05, 3)
        u = 0.5 * u_r + 0.5 * u_h
        for key, value in (("x", x), ("goal", goal), ("u_h", u_h), ("u_r", u_r), ("u", u)):
            out[key][i] = value
        x = x + (2.0 / rate) * (u - np.sign(x - goal) * W)
        if np.linalg.norm(x - goal) < 0.03:
            phase = (phase + 1) % 4
    out["t"] = np.arange(n) / rate
    return out


def write_csv(rng: np.random.Generator) -> None:
    """Two participants x two trials in one CSV: epoch-ms times with jitter and every quirk."""
    lines = ["timestamp_ms,participant,condition,trial,ee_x_mm,ee_y_mm,ee_z_mm,cmd_x,cmd_y,cmd_z,"
             "assist_x,assist_y,assist_z,goal_x,goal_y,goal_z"]
    start = EPOCH_MS
    for who, cond in (("P01", "bias-x"), ("P02", "bias-x")):
        for trial in (1, 2):
            s = session(rng, 10.0, 20.0)
            stamps = start + np.round(s["t"] * 1000 + rng.uniform(-4, 4, len(s["t"]))).astype(np.int64)
            for i in range(len(stamps)):
                mm = s["x"][i] * 1000
                cells = [str(stamps[i]), who, cond, f"{who}-{trial}", *(f"{v:.2f}" for v in mm), *(f"{v:.4f}" for v in s["u_h"][i]),
                         *(f"{v:.4f}" for v in s["u_r"][i]), *(f"{v:.3f}" for v in s["goal"][i])]
                lines.append(",".join(cells))
                if i in (40, 41, 120):  # the logger wrote the row twice
                    lines.append(",".join(cells))
            start = int(stamps[-1]) + 60_000
    lines[300] = lines[300].replace(lines[300].split(",")[4], "nan", 1)  # a dropped sensor reading
    cells = lines[500].split(",")
    cells[8] = ""  # an empty command cell
    lines[500] = ",".join(cells)
    lines.insert(650, lines[640])  # a row logged late (its time is in the past)
    lines.append(lines[-1][: len(lines[-1]) // 2])  # the logger was killed mid-line
    (HERE / "csv").mkdir(exist_ok=True)
    (HERE / "csv" / "arm_study.csv").write_text("\n".join(lines) + "\n")


def write_jsonl(rng: np.random.Generator) -> None:
    """One participant, two episodes, nested keys and ISO 8601 times, logged at an irregular ~25 Hz."""
    out = []
    base = datetime(2024, 4, 25, 9, 30, tzinfo=timezone.utc).timestamp()
    for ep in range(2):
        s = session(rng, 8.0, 25.0)
        t = s["t"] + np.cumsum(rng.uniform(-0.004, 0.004, len(s["t"])))
        for i in range(len(t)):
            stamp = datetime.fromtimestamp(base + ep * 600 + t[i], tz=timezone.utc).isoformat(timespec="microseconds")
            out.append(json.dumps({"time": stamp, "episode": ep, "user": "P03",
                                   "ee": {"pos": [round(v, 5) for v in s["x"][i]]},
                                   "cmd": {"vx": round(s["u_h"][i, 0], 4), "vy": round(s["u_h"][i, 1], 4), "vz": round(s["u_h"][i, 2], 4)},
                                   "goal": [round(v, 3) for v in s["goal"][i]]}))
    out.insert(100, "{\"time\": \"2024-04-25T09:30:04")  # a line cut by a crash
    (HERE / "jsonl").mkdir(exist_ok=True)
    (HERE / "jsonl" / "arm_session.jsonl").write_text("\n".join(out) + "\n")


def write_lerobot(rng: np.random.Generator) -> None:
    """A LeRobot v2.1 dataset of two episodes at 20 fps (names as a dict, as some converters write them)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = HERE / "lerobot" / "arm_v21"
    shutil.rmtree(root, ignore_errors=True)
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    episodes, index = [], 0
    for ep in range(2):
        s = session(rng, 6.0, 20.0)
        n = len(s["t"])
        table = pa.table({
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(s["x"].astype(np.float32).ravel()), 3),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(s["u_h"].astype(np.float32).ravel()), 3),
            "observation.goal": pa.FixedSizeListArray.from_arrays(pa.array(s["goal"].astype(np.float32).ravel()), 3),
            "timestamp": pa.array(s["t"].astype(np.float32)), "frame_index": pa.array(np.arange(n)),
            "episode_index": pa.array(np.full(n, ep)), "index": pa.array(index + np.arange(n)),
            "task_index": pa.array(np.zeros(n, np.int64)),
        })
        pq.write_table(table, root / "data" / "chunk-000" / f"episode_{ep:06d}.parquet")
        episodes.append({"episode_index": ep, "tasks": ["Trace the diamond."], "length": n})
        index += n
    vec = {"dtype": "float32", "shape": [3]}
    info = {
        "codebase_version": "v2.1", "robot_type": "toy_arm", "total_episodes": 2, "total_frames": index, "total_tasks": 1,
        "total_videos": 0, "total_chunks": 1, "chunks_size": 1000, "fps": 20, "splits": {"train": "0:2"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", "video_path": None,
        "features": {
            "observation.state": {**vec, "names": {"axes": ["x", "y", "z"]}}, "action": {**vec, "names": ["vx", "vy", "vz"]},
            "observation.goal": {**vec, "names": [["x", "y", "z"]]},
            **{k: {"dtype": "int64", "shape": [1], "names": None} for k in ("frame_index", "episode_index", "index", "task_index")},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "Trace the diamond."}) + "\n")
    (root / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps({"episode_index": e["episode_index"], "stats": {}}) + "\n"
                                                                for e in episodes))


ARM_XML = """<mujoco model="toy_arm">
  <compiler angle="radian" meshdir="/home/recorder/robosuite/models/assets/robots/toy/meshes/"/>
  <asset>
    <mesh name="link1_vis" file="/home/recorder/robosuite/models/assets/robots/toy/meshes/link1.stl"/>
    <mesh name="link2_vis" file="/home/recorder/robosuite/models/assets/robots/toy/meshes/link2.stl"/>
    <texture name="floor_tex" type="2d" file="/home/recorder/robosuite/models/assets/textures/wood.png"/>
    <material name="floor_mat" texture="floor_tex"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" material="floor_mat"/>
    <body name="base" pos="0 0 0.1">
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom type="cylinder" size="0.05 0.05"/>
      <body name="link1" pos="0 0 0">
        <joint name="shoulder" type="hinge" axis="0 1 0"/>
        <geom type="mesh" mesh="link1_vis"/>
        <body name="link2" pos="0.4 0 0">
          <joint name="elbow" type="hinge" axis="0 1 0"/>
          <geom type="mesh" mesh="link2_vis"/>
          <site name="ee_site" pos="[0.3, 0, 0]" size="0.01"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def arm_fk(q: np.ndarray) -> np.ndarray:
    """End-effector position (m) of the toy arm for joint angles (N, 3): yaw, shoulder, elbow (closed form)."""
    reach = 0.4 * np.cos(q[:, 1]) + 0.3 * np.cos(q[:, 1] + q[:, 2])
    height = 0.1 - 0.4 * np.sin(q[:, 1]) - 0.3 * np.sin(q[:, 1] + q[:, 2])
    return np.stack([reach * np.cos(q[:, 0]), reach * np.sin(q[:, 0]), height], axis=1)


def arm_joints(rng: np.random.Generator, n: int, rate: float) -> np.ndarray:
    """A smooth joint trajectory (N, 3) of a person reaching around."""
    t = np.arange(n) / rate
    phase = rng.uniform(0, 2 * np.pi, 3)
    return np.stack([0.6 * np.sin(0.5 * t + phase[0]), 0.4 + 0.3 * np.sin(0.7 * t + phase[1]), 0.8 + 0.4 * np.sin(0.9 * t + phase[2])], 1)


def write_hdf5(rng: np.random.Generator) -> None:
    """A robomimic-layout file (stores eef positions) and a raw robosuite recording (states + actions only)."""
    import h5py

    (HERE / "hdf5" / "robosuite_arm").mkdir(parents=True, exist_ok=True)
    rate = 20.0
    with h5py.File(HERE / "hdf5" / "robomimic_arm.hdf5", "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "ToyReach", "type": 1, "env_kwargs": {"control_freq": rate, "robots": "Toy"}})
        total = 0
        for d in range(3):
            q = arm_joints(rng, 120, rate)
            ee = arm_fk(q)
            vel = np.gradient(ee, axis=0) * rate
            command = np.clip(vel + rng.normal(0, 0.01, vel.shape), -1, 1)
            actions = np.concatenate([command, np.zeros((len(q), 3)), -np.ones((len(q), 1))], 1)
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = len(q)
            g.attrs["model_file"] = ARM_XML
            g["actions"] = actions
            g["states"] = np.concatenate([np.arange(len(q))[:, None] / rate, q, np.gradient(q, axis=0) * rate], 1)
            g["obs/robot0_eef_pos"] = ee
            g["obs/robot0_joint_pos"] = q
            g["rewards"] = np.zeros(len(q))
            g["dones"] = (np.arange(len(q)) == len(q) - 1).astype(np.int64)
            total += len(q)
        data.attrs["total"] = total
    with h5py.File(HERE / "hdf5" / "robosuite_arm" / "demo.hdf5", "w") as f:
        data = f.create_group("data")
        data.attrs["env"] = "ToyReach"
        data.attrs["env_info"] = json.dumps({"env_name": "ToyReach", "robots": "Toy", "controller_configs": {"type": "OSC_POSITION"}})
        for d in (1, 2):
            q = arm_joints(rng, 100, rate)
            ee = arm_fk(q)
            g = data.create_group(f"demo_{d}")
            g.attrs["model_file"] = ARM_XML
            g["states"] = np.concatenate([0.002 + np.arange(len(q))[:, None] / rate, q, np.gradient(q, axis=0) * rate], 1)
            g["actions"] = np.concatenate([np.gradient(ee, axis=0) * rate, -np.ones((len(q), 1))], 1)
    ET.fromstring(ARM_XML)


def _pose(ts: object, stamp_ns: int, x: np.ndarray) -> object:
    types = ts.types  # type: ignore[attr-defined]
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    Pose, Point, Quat = types["geometry_msgs/msg/Pose"], types["geometry_msgs/msg/Point"], types["geometry_msgs/msg/Quaternion"]
    fields = Header.__dataclass_fields__
    stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    header = Header(seq=0, stamp=stamp, frame_id="base") if "seq" in fields else Header(stamp=stamp, frame_id="base")
    return types["geometry_msgs/msg/PoseStamped"](header=header, pose=Pose(position=Point(x=x[0], y=x[1], z=x[2]),
                                                                           orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)))


def _twist(ts: object, u: np.ndarray) -> object:
    types = ts.types  # type: ignore[attr-defined]
    V = types["geometry_msgs/msg/Vector3"]
    return types["geometry_msgs/msg/Twist"](linear=V(x=u[0], y=u[1], z=u[2]), angular=V(x=0.0, y=0.0, z=0.0))


def message_stream(rng: np.random.Generator) -> list[tuple[str, int, str, np.ndarray]]:
    """(topic, log time ns, msgtype, value): the pose at 50 Hz, the commands at 10 Hz, for 6 s."""
    s = session(rng, 6.0, 50.0)
    t0 = EPOCH_MS * 1_000_000
    out = []
    for i, t in enumerate(s["t"]):
        ns = t0 + int(round(t * 1e9)) + int(rng.integers(0, 2_000_000))
        out.append(("/ee_pose", ns, "geometry_msgs/msg/PoseStamped", s["x"][i]))
        if i % 5 == 0:
            out.append(("/cmd_vel", ns + 1_000_000, "geometry_msgs/msg/Twist", s["u_h"][i]))
            out.append(("/assist_vel", ns + 1_500_000, "geometry_msgs/msg/Twist", s["u_r"][i]))
    return sorted(out, key=lambda m: m[1])


def write_bags(rng: np.random.Generator) -> None:
    """The same kind of stream as a ROS 1 bag and as ROS 2 bags with sqlite3 and mcap storage."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    folder = HERE / "rosbag"
    folder.mkdir(exist_ok=True)
    ros1, ros2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)
    (folder / "arm_ros1.bag").unlink(missing_ok=True)
    stream = message_stream(rng)
    with Writer1(folder / "arm_ros1.bag") as bag:
        conns = {t: bag.add_connection(t, m, typestore=ros1) for t, m in sorted({(t, m) for t, _, m, _ in stream})}
        for topic, ns, msgtype, v in stream:
            msg = _pose(ros1, ns, v) if "Pose" in msgtype else _twist(ros1, v)
            bag.write(conns[topic], ns, ros1.serialize_ros1(msg, msgtype))
    for name, plugin in (("arm_ros2_sqlite3", StoragePlugin.SQLITE3), ("arm_ros2_mcap", StoragePlugin.MCAP)):
        shutil.rmtree(folder / name, ignore_errors=True)
        stream = message_stream(rng)
        with Writer2(folder / name, version=8, storage_plugin=plugin) as bag:
            conns = {t: bag.add_connection(t, m, typestore=ros2) for t, m in sorted({(t, m) for t, _, m, _ in stream})}
            for topic, ns, msgtype, v in stream:
                msg = _pose(ros2, ns, v) if "Pose" in msgtype else _twist(ros2, v)
                bag.write(conns[topic], ns, ros2.serialize_cdr(msg, msgtype))


def write_mcap(rng: np.random.Generator) -> None:
    """MCAP files with ros2msg (CDR), ros1msg and JSON messages."""
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    folder = HERE / "mcap"
    folder.mkdir(exist_ok=True)
    for encoding, store in (("ros2", Stores.ROS2_HUMBLE), ("ros1", Stores.ROS1_NOETIC), ("json", None)):
        ts = get_typestore(store) if store else None
        stream = message_stream(rng)
        with open(folder / f"arm_{encoding}.mcap", "wb") as fh:
            writer = Writer(fh, compression=CompressionType.NONE)
            writer.start(profile="ros2" if encoding == "ros2" else "ros1" if encoding == "ros1" else "", library="midle examples")
            channels = {}
            for topic, msgtype in sorted({(t, m) for t, _, m, _ in stream}):
                if ts is None:
                    schema = writer.register_schema(msgtype, "jsonschema", json.dumps({"type": "object"}).encode())
                    channels[topic] = writer.register_channel(topic, "json", schema)
                else:
                    short = msgtype.replace("/msg/", "/")
                    text, _ = ts.generate_msgdef(msgtype, ros_version=2 if encoding == "ros2" else 1)
                    schema = writer.register_schema(msgtype if encoding == "ros2" else short, f"{encoding}msg", text.encode())
                    channels[topic] = writer.register_channel(topic, "cdr" if encoding == "ros2" else "ros1", schema)
            for topic, ns, msgtype, v in stream:
                writer.add_message(channels[topic], ns, _encode(ts, encoding, msgtype, ns, v), ns)
            writer.finish()


def _encode(ts: object, encoding: str, msgtype: str, ns: int, v: np.ndarray) -> bytes:
    if encoding == "json":
        if "Pose" in msgtype:
            stamp = {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}
            return json.dumps({"header": {"stamp": stamp, "frame_id": "base"},
                               "pose": {"position": {"x": v[0], "y": v[1], "z": v[2]}}}).encode()
        return json.dumps({"linear": {"x": v[0], "y": v[1], "z": v[2]}, "angular": {"x": 0, "y": 0, "z": 0}}).encode()
    msg = _pose(ts, ns, v) if "Pose" in msgtype else _twist(ts, v)
    if encoding == "ros2":
        return bytes(ts.serialize_cdr(msg, msgtype))  # type: ignore[attr-defined]
    return bytes(ts.serialize_ros1(msg, msgtype))  # type: ignore[attr-defined]


def main() -> None:
    """Write every example log (deterministic: one seed per format)."""
    write_csv(np.random.default_rng(1))
    write_jsonl(np.random.default_rng(2))
    write_lerobot(np.random.default_rng(3))
    write_hdf5(np.random.default_rng(4))
    write_bags(np.random.default_rng(5))
    write_mcap(np.random.default_rng(6))


if __name__ == "__main__":
    main()
