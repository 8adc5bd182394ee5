"""Starting mapping files, one per format, printed by `midle ingest --print-mapping-template`.

Given the logs too (``midle ingest FILE --print-mapping-template``), the file names what they hold that a plain template
would miss: several operators in one recording (robosuite's ``num_users`` with ``user_info/N`` groups, or a field naming
each row's operator), read one episode per operator and demo through ``[source] participants``.
"""

from __future__ import annotations

import json
from pathlib import Path

from midle_cli import ingest
from midle_cli.errors import UsageError

_COMMON = """
[units]                  # source units, converted to SI: m cm mm um in ft rad deg m/s cm/s mm/s rad/s deg/s
# state = "mm"

[scale]                  # factor per entry (or one for all) after the unit; -1 flips an axis
# command = [1.0, -1.0, 1.0]

[offset]                 # added after scaling (move the origin of the frame)
# state = [0.0, 0.0, -0.9]

[order]                  # which source entry feeds each output entry (axis order), 0-based
# state = [1, 0, 2]

[limits]                 # valid range: one [low, high] for all entries, or one pair per entry
# command = [-1.0, 1.0]  # values outside are dropped and filled (ingest.out_of_range = drop) or clipped (clip)

[resample]               # linear (default for state), previous (default for the others), mean or sum per frame
# goal = "previous"
"""

TEMPLATES = {
    "csv": """# midle ingest mapping: CSV (one file per episode, or an episode column)
[source]
format = "csv"
time = "t"               # column with each row's time; leave out and give `rate` for evenly spaced rows
time_unit = "s"          # s ms us ns epoch_s epoch_ms epoch_us epoch_ns iso8601
# rate = 30.0            # rows per second when there is no time column
episode = "trial"        # column that names the episode; leave out for one episode per file
participant = "subject"  # column; or pass --participant P
condition = "condition"  # column; or pass --condition C
# delimiter = ","        # default: guessed from the header (, ; tab |)

[signals]                # column names, in the task's entry order (robot-arm: x, y, z)
state = ["ee_x", "ee_y", "ee_z"]          # observation.state: end-effector position
command = ["cmd_x", "cmd_y", "cmd_z"]     # action: the human's command uH
# assist = ["ur_x", "ur_y", "ur_z"]       # assist.action: the robot's uR (default: uR = uH, no robot)
# executed = ["u_x", "u_y", "u_z"]        # action.executed: u (default: alpha uR + (1 - alpha) uH)
goal = ["goal_x", "goal_y", "goal_z"]     # observation.goal: columns, or numbers for a fixed goal
""",
    "jsonl": """# midle ingest mapping: JSON Lines (one object per line)
[source]
format = "jsonl"
time = "stamp"           # key; nested keys with dots (header.stamp)
time_unit = "epoch_ms"
episode = "episode"
participant = "who"

[signals]                # keys, dotted paths, list entries (pos[0]) or whole lists (pos)
state = "ee.pos"                          # a list of 3 numbers
command = ["cmd.vx", "cmd.vy", "cmd.vz"]
goal = [0.5, 0.15, 0.2]                   # a fixed goal
""",
    "lerobot": """# midle ingest mapping: LeRobot dataset folder (v2.0, v2.1, v3.0)
# Without a mapping: time = timestamp, episode = episode_index, state = observation.state,
# command = action (each must then have the task's number of entries).
[source]
format = "lerobot"
time = "timestamp"
episode = "episode_index"
# condition = "task"     # the episode's task string

[signals]                # feature keys; pick entries by index, slice or name: feature[3], feature[0:3], feature[kElbow]
state = ["observation.state[kRightShoulderPitch]", "observation.state[kRightShoulderRoll]", "observation.state[kRightElbow]"]
command = ["action[kRightShoulderPitch]", "action[kRightShoulderRoll]", "action[kRightElbow]"]
""",
    "hdf5": """# midle ingest mapping: HDF5 (robomimic data/demo_N/{actions, states, obs/*}, or raw robosuite states + actions)
# Without a mapping: time from the env's control_freq (else states[0], the simulator time),
# state = obs/robot0_eef_pos, command = actions[0:m].
[source]
format = "hdf5"
# layout = "auto"        # auto, robomimic or robosuite
# rate = 20.0            # control steps per second, when the file does not say
# time = "states[0]"     # or the simulator time stored in the first column of states

[signals]                # datasets of each demo group; entries by index or slice
state = "site:gripper0_grip_site"   # kinematic replay of states through the demo's model_file (MuJoCo)
# state = "obs/robot0_eef_pos"      # when the file stores the end-effector position
command = "actions[0:3]"            # OSC delta-position command, in [-1, 1]; to get m/s, in [scale] below set
                                    # command = output_max (0.05 m per step) x control_freq (20 Hz) = 1.0
""",
    "rosbag": """# midle ingest mapping: ROS 1 bag, or ROS 2 bag folder (sqlite3 or mcap storage); one episode per bag
[source]
format = "rosbag"
clock = "log"            # log (when the bag received each message) or header (its header.stamp)

[signals]                # /topic.field.path; a message field expands to its numeric fields
state = "/ee_pose.pose.position"          # geometry_msgs/PoseStamped -> x, y, z
command = "/cmd_vel.linear"               # geometry_msgs/Twist -> x, y, z
# assist = "/assist_vel.linear"
goal = [0.5, 0.15, 0.2]
""",
    "mcap": """# midle ingest mapping: MCAP file (ros2msg, ros1msg or JSON messages); one episode per file
[source]
format = "mcap"
clock = "log"            # log, publish or header

[signals]                # /topic.field.path; JSON messages use their keys
state = "/ee_pose.pose.position"
command = "/cmd_vel.linear"
goal = [0.5, 0.15, 0.2]
""",
}


OPERATOR_FIELDS = ("operator", "operator_id", "user", "user_id", "participant", "participant_id", "subject", "subject_id", "who")
"""Field names that hold each row's operator in tabular and LeRobot recordings (compared without case)."""


def template(fmt: str, paths: list[Path] | None = None) -> str:
    """The starting mapping file of a format; given logs, with what they hold that the file must name (several operators)."""
    if paths and fmt == "auto":
        fmt = ingest.detect(paths)
    if fmt not in TEMPLATES:
        raise UsageError(f"--print-mapping-template needs --format {'|'.join(TEMPLATES)}, got '{fmt}'")
    text = TEMPLATES[fmt]
    if paths:
        files = ingest.expand(fmt, paths)
        text = _with_operators(text, fmt, files[0]) if files else text
    return text + _COMMON


def _with_operators(text: str, fmt: str, path: Path) -> str:
    """The template with the [source] lines that read each operator of ``path``, where it holds several."""
    if fmt == "hdf5":
        from midle_cli.ingest import hdf5

        keys, fields, declared = hdf5.operators(path)
        if len(keys) < 2:
            return text
        block = ", ".join(f'{k} = "operator-{k}"' for k in keys)
        time = "timestamp" if "timestamp" in fields else None
        command = next((f for f in ("dpos", "action", "actions", "command") if f in fields), fields[0] if fields else "dpos")
        lines = [f"# {path.name}: {len(keys)} operators (num_users {declared}, user_info/{', user_info/'.join(keys)}; each holds "
                 f"{', '.join(fields)}): one episode per operator and demo",
                 f"participants = {{ {block} }}   # name each operator"]
        text = text.replace('[source]\nformat = "hdf5"\n', '[source]\nformat = "hdf5"\n' + "\n".join(lines) + "\n", 1)
        text = text.replace('command = "actions[0:3]"', f'command = "user_info/{{operator}}/{command}"', 1)
        clock = f'\n[time]                   # each operator\'s commands on their own clock\ncommand = "user_info/{{operator}}/{time}"\n'
        return text + (clock if time else "")
    column = _operator_field(fmt, path)
    if column is None:
        return text
    note = f'participant = "{column}"   # {path.name}: each row\'s operator'
    if 'participant = "subject"' in text or 'participant = "who"' in text:
        return text.replace('participant = "subject"', note, 1).replace('participant = "who"', note, 1)
    return text.replace(f'format = "{fmt}"\n', f'format = "{fmt}"\n{note}\n', 1)


def _operator_field(fmt: str, path: Path) -> str | None:
    """The field of a CSV, JSONL or LeRobot recording that names each row's operator, if one does."""
    try:
        if fmt == "lerobot":
            names = list(json.loads((path / "meta" / "info.json").read_text(encoding="utf-8")).get("features", {}))
        elif fmt == "csv":
            first = path.read_text(encoding="utf-8", errors="replace").split("\n", 1)[0]
            names = [c.strip().strip('"') for c in first.split(max([",", ";", "\t", "|"], key=first.count))]
        elif fmt == "jsonl":
            first = path.read_text(encoding="utf-8", errors="replace").split("\n", 1)[0]
            names = list(json.loads(first)) if first.strip().startswith("{") else []
        else:
            return None
    except (OSError, ValueError, AttributeError):
        return None
    return next((n for n in names if n.lower() in OPERATOR_FIELDS), None)
