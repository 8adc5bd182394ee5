"""Message logs (ROS bags, MCAP): topic/field references and one episode per log.

A reference is ``/topic.field.path``: the topic, then a dotted path into the message
(``/ee_pose.pose.position``); ``[i]`` or ``[a:b]`` picks entries of an array field, and a
field that is itself a message expands to its numeric fields in order (a Point to x, y, z).
All references of one signal must name one topic. Each topic is its own clock: ``log`` (when
the log received the message, the default), ``publish`` (MCAP) or ``header`` (the message's
``header.stamp``; a topic whose messages have no header, such as Twist, keeps its log time).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from midle_cli.errors import InvalidInputError, UsageError, one_of
from midle_cli.ingest.mapping import SIGNALS, Mapping
from midle_cli.ingest.source import MISSING, Clock, ReadContext, Signal, SourceEpisode, constants, shape_signal

CLOCKS = ("log", "publish", "header")
_SEGMENT = re.compile(r"^(?P<name>[^\[\]]+)(\[(?P<sel>-?\d*:?-?\d*)\])?$")


class TopicLog(NamedTuple):
    """The messages of one topic: receive / publish times (ns), raw-table rows and decoded messages."""

    log_ns: list[int]
    publish_ns: list[int]
    rows: list[int]
    messages: list[Any]

    def add(self, log_ns: int, publish_ns: int, row: int, message: Any) -> None:
        """Append one message of the topic: its receive and publish times, its raw-table row and its decoded content."""
        self.log_ns.append(log_ns)
        self.publish_ns.append(publish_ns)
        self.rows.append(row)
        self.messages.append(message)


def topic_logs(mapping: Mapping, topics: list[str], where: str) -> dict[str, TopicLog]:
    """An empty log for each topic the mapping's references name (of the log's ``topics``)."""
    wanted = {split_ref(r, topics, where)[0] for name in SIGNALS for r in mapping.refs(name)}
    return {t: TopicLog([], [], [], []) for t in wanted}


def check_recorded(path: Path, logs: dict[str, TopicLog], noun: str) -> None:
    """An InvalidInputError where a mapped topic has no message in the log at ``path`` (a ``noun``: file, bag)."""
    empty = [t for t, log in logs.items() if not log.messages]
    if empty:
        raise InvalidInputError(f"{path}: topic {empty[0]} has no messages; fix: map a topic the {noun} recorded")


def split_ref(ref: str, topics: list[str], where: str) -> tuple[str, str]:
    """(topic, field path) of a reference; the topic is the longest known topic the reference starts with."""
    matches = [t for t in topics if ref == t or ref.startswith(t + ".") or ref.startswith(t + "[")]
    if not matches:
        raise InvalidInputError(f"{where}: the mapping names '{ref}', but the log has no such topic; topics: {', '.join(sorted(topics))}")
    topic = max(matches, key=len)
    return topic, ref[len(topic):].lstrip(".")


def _fields(obj: Any) -> list[tuple[str, Any]]:
    if isinstance(obj, dict):
        return list(obj.items())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj) if not f.name.startswith("_")]
    names = getattr(obj, "__slots__", None)
    if names is None and hasattr(obj, "__dict__"):
        names = list(vars(obj))
    if isinstance(names, str):
        names = [names]
    return [(k, getattr(obj, k)) for k in names or [] if not k.startswith("_") and hasattr(obj, k)]


def _numbers(obj: Any) -> list[float] | None:
    if isinstance(obj, bool):
        return [float(obj)]
    if isinstance(obj, (int, float, np.integer, np.floating)):
        return [float(obj)]
    if isinstance(obj, np.ndarray):
        return obj.astype(np.float64).reshape(-1).tolist() if obj.dtype.kind in "biuf" else None
    if isinstance(obj, (list, tuple)):
        out: list[float] = []
        for item in obj:
            sub = _numbers(item)
            if sub is None:
                return None
            out += sub
        return out
    if isinstance(obj, (str, bytes)) or obj is None:
        return None
    out = []
    for _, value in _fields(obj):
        sub = _numbers(value)
        if sub is not None:
            out += sub
    return out


def value(message: Any, path: str) -> list[float] | None:
    """The numbers at a field path of a decoded message (None when the path is absent or not numeric)."""
    node = message
    for part in [p for p in path.split(".") if p]:
        match = _SEGMENT.match(part)
        if match is None:
            return None
        fields = dict(_fields(node))
        if match["name"] not in fields:
            return None
        node = fields[match["name"]]
        if match["sel"] is not None:
            seq = list(node) if isinstance(node, (list, tuple, np.ndarray)) else None
            if seq is None:
                return None
            if ":" in match["sel"]:
                a, b = (int(v) if v else None for v in match["sel"].split(":"))
                node = seq[slice(a, b)]
            else:
                i = int(match["sel"])
                if not -len(seq) <= i < len(seq):
                    return None
                node = seq[i]
    return _numbers(node)


def stamp_ns(message: Any) -> int | None:
    """``header.stamp`` of a message in ns (ROS 2 sec/nanosec, ROS 1 secs/nsecs), or None."""
    header = dict(_fields(message)).get("header")
    stamp = dict(_fields(header)).get("stamp") if header is not None else None
    if stamp is None:
        return None
    f = dict(_fields(stamp))
    sec, nsec = f.get("sec", f.get("secs")), f.get("nanosec", f.get("nsecs"))
    if sec is None or nsec is None:
        return None
    return int(sec) * 1_000_000_000 + int(nsec)


def _times(log: TopicLog, clock: str, topic: str, where: str) -> list[int | None]:
    if clock == "log":
        return [int(t) for t in log.log_ns]
    if clock == "publish":
        return [int(t) for t in log.publish_ns]
    stamps = [stamp_ns(msg) for msg in log.messages]
    if all(s is None for s in stamps):  # a message type without a header (Twist): its log time
        return [int(t) for t in log.log_ns]
    return stamps


def episode(source: str, key: str, logs: dict[str, TopicLog], mapping: Mapping, ctx: ReadContext, raw_file: str) -> SourceEpisode:
    """One episode from the decoded messages of a log's topics."""
    clock_kind = mapping.options.get("clock", "log")
    one_of(f"mapping file {mapping.where}: [source] clock", clock_kind, CLOCKS)
    where = f"{source} (mapping {mapping.where})"
    plan: dict[str, tuple[str, list[str]]] = {}
    for name, refs in mapping.mapped():
        parts = [split_ref(r, list(logs), where) for r in refs]
        topics = sorted({t for t, _ in parts})
        if len(topics) > 1:
            raise UsageError(f"{mapping.where}: [signals] {name} mixes topics {', '.join(topics)}; give one topic per signal")
        plan[name] = (topics[0], [p for _, p in parts])
    for need in ("state", "command"):
        if need not in plan:
            raise UsageError(f"{where}: no mapping for {need}; topics: {', '.join(sorted(logs))}")
    used = sorted({t for t, _ in plan.values()})
    times = {t: _times(logs[t], clock_kind, t, where) for t in used}
    origin = min((v for ts in times.values() for v in ts if v is not None), default=0)
    clocks = [Clock(t, np.array([np.nan if v is None else (v - origin) * 1e-9 for v in times[t]]), raw_file,
                    np.asarray(logs[t].rows, dtype=np.int64), clock_kind) for t in used]
    signals = {}
    for name, (topic, paths) in plan.items():
        values, status, labels = _signal(logs[topic], topic, paths, where)
        values, status, labels = shape_signal(name, values, status, mapping.spec(name), ctx.dims()[name], labels, mapping.where)
        signals[name] = Signal(used.index(topic), values, status, labels)
    return SourceEpisode(source, key, clocks, signals, constants(mapping, ctx.n, ctx.m), ctx.participant, ctx.condition, {})


def _signal(log: TopicLog, topic: str, paths: list[str], where: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    columns, labels = [], []
    for path in paths:
        rows = [value(msg, path) for msg in log.messages]
        width = next((len(r) for r in rows if r), 0)
        if width == 0:
            raise InvalidInputError(f"{where}: {topic}.{path} is not a numeric field of the messages on {topic}")
        block = np.full((len(rows), width), np.nan)
        st = np.zeros((len(rows), width), dtype=np.int8)
        for i, r in enumerate(rows):
            if r is not None and len(r) == width:
                block[i] = r
            else:
                st[i] = MISSING
        columns.append((block, st))
        labels += [f"{topic}.{path}[{j}]" if width > 1 else f"{topic}.{path}" for j in range(width)]
    return np.concatenate([c[0] for c in columns], 1), np.concatenate([c[1] for c in columns], 1), labels
