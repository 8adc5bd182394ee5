"""MCAP files with ROS 2 (``ros2msg`` / CDR), ROS 1 (``ros1msg``) or JSON messages.

Read with ``mcap`` and its ROS support packages (the ``mcap`` extra). One file is one episode.
The raw copy keeps every message's bytes with its topic, encoding, log and publish times, and
each schema's text.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import messages
from midle_cli.ingest.mapping import Mapping
from midle_cli.ingest.source import RawTable, ReadContext, ReadResult, SourceEpisode, check_rows, read_each


def _decoders() -> list[Any]:
    from mcap_ros1.decoder import DecoderFactory as Ros1Factory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    return [Ros2Factory(), Ros1Factory()]


def _decode(factories: list[Any], cache: dict[int, Any], schema: Any, channel: Any, data: bytes) -> Any:
    if channel.message_encoding == "json":
        return json.loads(data)
    if channel.id not in cache:
        cache[channel.id] = next((d for f in factories if (d := f.decoder_for(channel.message_encoding, schema))), None)
    decoder = cache[channel.id]
    if decoder is None:
        raise InvalidInputError(f"channel {channel.topic} uses encoding '{channel.message_encoding}', which is not supported "
                                "(ros2msg, ros1msg, json)")
    return decoder(data)


def _count(path: Path) -> int:
    """A file's messages as its summary's statistics count them (0 without a summary: counted while reading)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return int(summary.statistics.message_count) if summary and summary.statistics else 0


def _read_file(path: Path, k: int, mapping: Mapping, ctx: ReadContext, earlier: int) -> tuple[SourceEpisode, RawTable]:
    from mcap.reader import make_reader

    factories = _decoders()
    cache: dict[int, Any] = {}
    raw: dict[str, list[Any]] = {"topic": [], "encoding": [], "log_time_ns": [], "publish_time_ns": [], "data": []}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = list(summary.channels.values()) if summary else []
        logs = messages.topic_logs(mapping, sorted({c.topic for c in channels}), f"{path} (mapping {mapping.where})")
        schemas = {}
        for row, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
            check_rows(earlier + row + 1, str(path), "messages", ctx.max_rows, " (counted while reading: its summary declares fewer)")
            raw["topic"].append(channel.topic)
            raw["encoding"].append(channel.message_encoding)
            raw["log_time_ns"].append(int(message.log_time))
            raw["publish_time_ns"].append(int(message.publish_time))
            raw["data"].append(bytes(message.data))
            if schema is not None:
                schemas[channel.topic] = f"{schema.name}\n{schema.data.decode(errors='replace')}"
            if channel.topic in logs:
                decoded = _decode(factories, cache, schema, channel, message.data)
                logs[channel.topic].add(int(message.log_time), int(message.publish_time), row, decoded)
    name = f"{k:03d}-{path.stem}"
    table = pa.table({"topic": pa.array(raw["topic"], pa.string()), "encoding": pa.array(raw["encoding"], pa.string()),
                      "log_time_ns": pa.array(raw["log_time_ns"], pa.int64()),
                      "publish_time_ns": pa.array(raw["publish_time_ns"], pa.int64()), "data": pa.array(raw["data"], pa.binary())})
    table = table.replace_schema_metadata({f"schema:{t}": s for t, s in schemas.items()})
    messages.check_recorded(path, logs, "file")
    return messages.episode(str(path), path.stem, logs, mapping, ctx, f"raw/{name}.parquet"), RawTable(name, table)


def read(paths: list[Path], fmt: str, mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """Read MCAP files, one episode each; refused before reading when their summaries count more than ``ctx.max_rows`` messages."""
    return read_each(paths, ctx, _count, lambda p, k, used: _read_file(p, k, mapping, ctx, used), "MCAP file", "file")
