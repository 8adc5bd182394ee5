"""ROS 1 bags (``.bag``) and ROS 2 bags (folders with ``metadata.yaml``, sqlite3 or mcap storage).

Read with ``rosbags`` (the ``ros`` extra). One bag is one episode. The raw copy keeps every
message of every topic as the serialized bytes the bag holds, with its topic, type and receive
time, and each connection's message definition, so the bag can be decoded again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import contain, messages
from midle_cli.ingest.mapping import Mapping
from midle_cli.ingest.source import RawTable, ReadContext, ReadResult, SourceEpisode, check_rows, read_each


def _check_bag_files(path: Path) -> None:
    """A ROS 2 bag's metadata.yaml names its storage files: each must lie inside the bag's folder (exit 3 otherwise)."""
    if not (path / "metadata.yaml").is_file():
        return
    from ruamel.yaml import YAML, YAMLError

    try:
        meta = YAML(typ="safe").load((path / "metadata.yaml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, YAMLError) as exc:
        raise InvalidInputError(f"{path / 'metadata.yaml'}: cannot be read ({str(exc).splitlines()[0][:160]})") from None
    info = meta.get("rosbag2_bagfile_information", {}) if isinstance(meta, dict) else {}
    names = info.get("relative_file_paths", []) if isinstance(info, dict) else []
    leaving = [str(n) for n in names if not isinstance(n, str) or contain.safe_join(path, n) is None]
    if leaving:
        raise InvalidInputError(f"{path / 'metadata.yaml'}: relative_file_paths names files outside the bag folder "
                                f"({', '.join(leaving[:3])}); nothing was read; fix: keep the bag's files in its folder")


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    _check_bag_files(path)
    return AnyReader([path], default_typestore=get_typestore(Stores.LATEST))


def _count(path: Path) -> int:
    """A bag's messages as its index or metadata.yaml counts them (no message read)."""
    with _reader(path) as reader:
        return int(reader.message_count)


def _read_bag(path: Path, k: int, mapping: Mapping, ctx: ReadContext, earlier: int) -> tuple[SourceEpisode, RawTable]:
    with _reader(path) as reader:
        connections = list(reader.connections)
        logs = messages.topic_logs(mapping, sorted({c.topic for c in connections}), f"{path} (mapping {mapping.where})")
        raw: dict[str, list[Any]] = {"topic": [], "msgtype": [], "log_time_ns": [], "data": []}
        for row, (conn, timestamp, data) in enumerate(reader.messages(connections=connections)):
            check_rows(earlier + row + 1, str(path), "messages", ctx.max_rows, " (counted while reading: more than its index declares)")
            raw["topic"].append(conn.topic)
            raw["msgtype"].append(conn.msgtype)
            raw["log_time_ns"].append(int(timestamp))
            raw["data"].append(bytes(data))
            if conn.topic in logs:
                logs[conn.topic].add(int(timestamp), int(timestamp), row, reader.deserialize(data, conn.msgtype))
        defs = {c.topic: f"{c.msgtype}\n{getattr(c, 'msgdef', '') or ''}" for c in connections}
    name = f"{k:03d}-{path.stem if path.is_file() else path.name}"
    table = pa.table({"topic": pa.array(raw["topic"], pa.string()), "msgtype": pa.array(raw["msgtype"], pa.string()),
                      "log_time_ns": pa.array(raw["log_time_ns"], pa.int64()), "data": pa.array(raw["data"], pa.binary())})
    table = table.replace_schema_metadata({f"msgdef:{t}": d for t, d in defs.items()})
    messages.check_recorded(path, logs, "bag")
    ep = messages.episode(str(path), path.stem if path.is_file() else path.name, logs, mapping, ctx, f"raw/{name}.parquet")
    return ep, RawTable(name, table)


def read(paths: list[Path], fmt: str, mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """Read ROS 1 / ROS 2 bags, one episode each; refused before reading when they hold more than ``ctx.max_rows`` messages."""
    return read_each(paths, ctx, _count, lambda p, k, used: _read_bag(p, k, mapping, ctx, used), "ROS bag", "bag")
