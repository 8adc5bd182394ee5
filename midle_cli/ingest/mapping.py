"""The mapping file: which source fields give time, state, commands and goal, and in what units.

A TOML file with the tables ``[source]`` (time, time unit, episode, participant, condition and
format options), ``[signals]`` (a source reference or a list of them per demos feature, or a
list of numbers for a constant), and per-signal ``[units]``, ``[scale]``, ``[offset]``,
``[order]``, ``[limits]`` and ``[resample]``. docs/formats.md describes every key, with an
example per format; ``midle ingest --print-mapping-template --format F`` prints a starting file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from midle_cli.errors import UsageError

SIGNALS = ("state", "command", "assist", "executed", "goal", "segment")
TIME_UNITS = ("s", "ms", "us", "ns", "epoch_s", "epoch_ms", "epoch_us", "epoch_ns", "epoch", "iso8601")
RESAMPLE = ("linear", "previous", "mean", "sum")
SOURCE_KEYS = ("format", "time", "time_unit", "rate", "episode", "participant", "condition", "delimiter", "layout", "clock",
               "participants", "command_type")
COMMAND_TYPES = ("velocity", "target", "delta")
"""How the logged command drives the state: a velocity (as logged), an absolute position target (the demos hold target - state,
the gap the robot's controller closes) or a position change per step (as logged, summed over each frame by default)."""
GOAL_FROM = ("final", "segment_end")
"""[signals] goal words: each episode's last state, or the state where each segment (of [signals] segment) ends."""
PER_SIGNAL = ("units", "scale", "offset", "order", "limits", "resample", "time", "threshold")
OPERATOR = "{operator}"  # replaced in every reference by each key of [source] participants
UNIT_NAMES = ("m", "cm", "mm", "um", "in", "ft", "rad", "deg", "m/s", "cm/s", "mm/s", "rad/s", "deg/s", "1")


@dataclass(frozen=True)
class SignalSpec:
    """How one demos feature is read: references or a constant, then order, unit, scale, offset."""

    refs: tuple[str, ...] = ()
    """Source references, in output order (a vector reference expands to all its entries)."""
    constant: tuple[float, ...] | None = None
    """A constant value instead of references (e.g. a fixed goal)."""
    order: tuple[int, ...] | None = None
    """Which expanded source entry feeds each output entry (axis order)."""
    unit: str | None = None
    """Source unit, converted to SI (mm -> m, deg -> rad)."""
    scale: tuple[float, ...] = (1.0,)
    """Factor per entry (or one for all) after the unit; a negative factor flips an axis."""
    offset: tuple[float, ...] = (0.0,)
    """Added per entry after scaling (frame origin)."""
    limits: tuple[tuple[float, float], ...] | None = None
    """Valid [low, high] per entry (or one pair for all); values outside are out of range."""
    resample: str = "previous"
    """linear (continuous signals), previous (commands, flags, goals), mean or sum over each frame's interval."""
    time: str | None = None
    """The signal's own time reference (HDF5: a dataset of the demo), in [source] time_unit; None: the source's time."""
    derive: str | None = None
    """goal only: taken from the states themselves, 'final' or 'segment_end' (GOAL_FROM), instead of references."""
    threshold: float | None = None
    """segment only: the level a continuous signal (a hand or gripper joint) crosses where one phase ends and the next begins."""


@dataclass(frozen=True)
class Mapping:
    """A parsed mapping file."""

    where: str = "default mapping"
    """The file (for messages)."""
    format: str | None = None
    time: str | None = None
    time_unit: str = "s"
    rate: float | None = None
    episode: str | None = None
    participant: str | None = None
    condition: str | None = None
    options: dict[str, str] = field(default_factory=dict)
    """Format options from [source]: delimiter (csv), layout (hdf5), clock (rosbag, mcap)."""
    signals: dict[str, SignalSpec] = field(default_factory=dict)
    participants: dict[str, str] = field(default_factory=dict)
    """Operator key -> participant: one source episode per operator, ``{operator}`` in references replaced by its key."""
    command_type: str = "velocity"
    """How the command drives the state (COMMAND_TYPES)."""

    def for_operator(self, key: str) -> Mapping:
        """A copy whose references and times name one operator's fields (``{operator}`` replaced by ``key``)."""
        def sub(ref: str | None) -> str | None:
            return None if ref is None else ref.replace(OPERATOR, key)

        signals = {name: dataclasses.replace(spec, refs=tuple(r.replace(OPERATOR, key) for r in spec.refs), time=sub(spec.time))
                   for name, spec in self.signals.items()}
        return dataclasses.replace(self, signals=signals, time=sub(self.time), participants={})

    def spec(self, name: str) -> SignalSpec:
        """The signal's spec (an empty one when the mapping does not name it)."""
        summed = name == "command" and self.command_type == "delta"
        return self.signals.get(name) or SignalSpec(resample="linear" if name == "state" else "sum" if summed else "previous")

    def refs(self, name: str, default: tuple[str, ...] = ()) -> tuple[str, ...]:
        """The signal's references, or ``default`` when the mapping gives neither references nor a constant."""
        spec = self.signals.get(name)
        if spec is None:
            return default
        return spec.refs

    def mapped(self) -> list[tuple[str, tuple[str, ...]]]:
        """Each signal read from the source (not a constant, not unmapped), in SIGNALS order, with its references."""
        return [(name, self.refs(name)) for name in SIGNALS if self.refs(name)]

    def with_defaults(self, **defaults: str | tuple[str, ...] | None) -> Mapping:
        """A copy where unset [source] keys / signals take a reader's defaults (e.g. LeRobot's names)."""
        changes: dict[str, Any] = {}
        signals = dict(self.signals)
        for key, value in defaults.items():
            if value is None:
                continue
            if key in SIGNALS:
                spec = signals.get(key) or self.spec(key)
                if not spec.refs and spec.constant is None:
                    signals[key] = dataclasses.replace(spec, refs=(value,) if isinstance(value, str) else tuple(value))
            elif getattr(self, key) is None:
                changes[key] = value
        return dataclasses.replace(self, signals=signals, **changes)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able content (recorded in the manifest; the file's path is not part of it).

        Keys at their defaults that came after the first mapping files (command_type velocity, a signal's derive and
        threshold unset) are left out, so that such a file's demos keep the id they had.
        """
        out = dataclasses.asdict(self)
        out.pop("where")
        if out["command_type"] == "velocity":
            del out["command_type"]
        for spec in out["signals"].values():
            for key in ("derive", "threshold"):
                if spec[key] is None:
                    del spec[key]
        return out


def load(path: Path | None) -> Mapping:
    """Read and check a mapping file; None gives the empty mapping (readers' defaults)."""
    if path is None:
        return Mapping()
    if path.exists() and not path.is_file():  # a FIFO would block the read forever
        raise UsageError(f"mapping file {path} is not a regular file (a FIFO, socket, device or folder); fix: give a TOML file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"mapping file {path} does not exist; fix: midle ingest --print-mapping-template --format F > {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"mapping file {path} cannot be read ({getattr(exc, 'strerror', None) or exc}); "
                         "fix: make it a readable UTF-8 file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"mapping file {path} is not valid TOML ({exc}); fix: check its syntax") from None
    except (RecursionError, ValueError):  # nested thousands deep, or an integer of over 4300 digits
        raise UsageError(f"mapping file {path} nests too deep or holds an integer too long to read; fix: check its values") from None
    return parse(data, str(path))


def parse(data: dict[str, Any], where: str) -> Mapping:
    """A Mapping from parsed TOML; every problem is collected and raised once (exit 2)."""
    problems: list[str] = []
    tables = ("source", "signals", *PER_SIGNAL)
    for key in data:
        if key not in tables:
            problems.append(f"unknown table [{key}] (valid: {', '.join(tables)})")
    source = _table(data, "source", problems)
    for key in source:
        if key not in SOURCE_KEYS:
            problems.append(f"unknown key [source] {key} (valid: {', '.join(SOURCE_KEYS)})")
    scalars = {k: source.get(k) for k in SOURCE_KEYS if k in source and k != "participants"}
    command_type = str(scalars.pop("command_type", "velocity"))
    if command_type not in COMMAND_TYPES:
        problems.append(f"[source] command_type must be one of {', '.join(COMMAND_TYPES)}, got {command_type!r}")
    participants = _participants(source.get("participants"), scalars, problems)
    for key, value in scalars.items():
        if key == "rate":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                problems.append(f"[source] rate must be a positive number (rows per second), got {value!r}")
        elif not isinstance(value, str) or not value:
            problems.append(f"[source] {key} must be a non-empty string, got {value!r}")
    unit = scalars.get("time_unit", "s")
    if unit not in TIME_UNITS:
        problems.append(f"[source] time_unit must be one of {', '.join(TIME_UNITS)}, got {unit!r}")
    signals = _signals(data, problems, command_type)
    if "goal" in signals and signals["goal"].derive == "segment_end" and not signals.get("segment", SignalSpec()).refs:
        problems.append('[signals] goal = "segment_end" needs [signals] segment, the field whose value changes where a segment ends')
    if problems:
        raise UsageError(f"mapping file {where}: " + "; ".join(problems))
    options = {k: str(v) for k, v in scalars.items() if k in ("delimiter", "layout", "clock")}
    return Mapping(
        where=where, format=scalars.get("format"), time=scalars.get("time"), time_unit="epoch_s" if unit == "epoch" else str(unit),
        rate=float(scalars["rate"] or 0) if "rate" in scalars else None, episode=scalars.get("episode"),
        participant=scalars.get("participant"), condition=scalars.get("condition"), options=options, signals=signals,
        participants=participants, command_type=str(command_type),
    )


def _participants(value: Any, scalars: dict[str, Any], problems: list[str]) -> dict[str, str]:
    """[source] participants: a table of operator key -> participant (non-empty strings), exclusive with participant."""
    if value is None:
        return {}
    if not isinstance(value, dict) or not value or not all(isinstance(v, str) and v for v in value.values()):
        problems.append(f"[source] participants must be a table of operator = \"participant\" (e.g. {{ 0 = \"p01\", 1 = \"p02\" }}), "
                        f"got {value!r}")
        return {}
    if "participant" in scalars:
        problems.append("[source] participants and participant exclude each other; fix: keep one")
    return {str(k): str(v) for k, v in value.items()}


def _table(data: dict[str, Any], name: str, problems: list[str]) -> dict[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, dict):
        problems.append(f"'{name}' must be a [{name}] table, got a value")
        return {}
    return table


def _signals(data: dict[str, Any], problems: list[str], command_type: str = "velocity") -> dict[str, SignalSpec]:
    per = {t: _table(data, t, problems) for t in PER_SIGNAL}
    sig = _table(data, "signals", problems)
    for table_name, table in [("signals", sig), *per.items()]:
        for key in table:
            if key not in SIGNALS:
                problems.append(f"unknown signal [{table_name}] {key} (valid: {', '.join(SIGNALS)})")
    out = {}
    for name in SIGNALS:
        if name not in sig and not any(name in t for t in per.values()):
            continue
        derive = sig.get(name) if name == "goal" and sig.get(name) in GOAL_FROM else None
        refs, constant = _refs(name, None if derive else sig.get(name), problems)
        kwargs: dict[str, Any] = {"refs": refs, "constant": constant, "derive": derive}
        summed = name == "command" and command_type == "delta"  # position changes add up over a frame
        kwargs["resample"] = per["resample"].get(name, "linear" if name == "state" else "sum" if summed else "previous")
        if kwargs["resample"] not in RESAMPLE:
            problems.append(f"[resample] {name} must be one of {', '.join(RESAMPLE)}, got {kwargs['resample']!r}")
        unit = per["units"].get(name)
        if unit is not None and unit not in UNIT_NAMES:
            problems.append(f"[units] {name} must be one of {', '.join(UNIT_NAMES)}, got {unit!r}")
        kwargs["unit"] = unit
        if name in per["time"]:
            time = per["time"][name]
            if not isinstance(time, str) or not time:
                problems.append(f"[time] {name} must be a reference to the signal's timestamps, got {time!r}")
            else:
                kwargs["time"] = time
        for key in ("scale", "offset"):
            if name in per[key]:
                kwargs[key] = _numbers(f"[{key}] {name}", per[key][name], problems)
        if name in per["threshold"]:
            level = per["threshold"][name]
            if name != "segment" or not _finite(level):
                problems.append(f"[threshold] {name} = {level!r}: only segment takes a threshold, a finite number (the level where a "
                                "phase ends)")
            else:
                kwargs["threshold"] = float(level)
        if name in per["order"]:
            order = per["order"][name]
            if not isinstance(order, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in order):
                problems.append(f"[order] {name} must be a list of entry indices, got {order!r}")
            else:
                kwargs["order"] = tuple(order)
        if name in per["limits"]:
            kwargs["limits"] = _limits(name, per["limits"][name], problems)
        out[name] = SignalSpec(**kwargs)
    return out


def _refs(name: str, value: Any, problems: list[str]) -> tuple[tuple[str, ...], tuple[float, ...] | None]:
    if value is None:
        return (), None
    if isinstance(value, str) and value:
        return (value,), None
    if isinstance(value, list) and value and all(isinstance(v, str) and v for v in value):
        return tuple(value), None
    if isinstance(value, list) and value and all(_finite(v) for v in value):
        return (), tuple(float(v) for v in value)
    problems.append(f"[signals] {name} must be a reference, a list of references or a list of finite numbers, got {value!r}")
    return (), None


def _finite(value: Any) -> bool:
    """Whether a TOML value is a finite number (not a bool, NaN or inf: the manifest is JSON and the grid needs real numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _numbers(label: str, value: Any, problems: list[str]) -> tuple[float, ...]:
    items = value if isinstance(value, list) else [value]
    if not items or not all(_finite(v) for v in items):
        problems.append(f"{label} must be a finite number or a list of finite numbers, got {value!r}")
        return (1.0,) if label.startswith("[scale]") else (0.0,)
    return tuple(float(v) for v in items)


def _limits(name: str, value: Any, problems: list[str]) -> tuple[tuple[float, float], ...] | None:
    pairs = [value] if isinstance(value, list) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value) else value
    ok = isinstance(pairs, list) and pairs and all(
        isinstance(p, list) and len(p) == 2 and all(_finite(v) for v in p) and p[0] <= p[1] for p in pairs
    )
    if not ok:
        problems.append(f"[limits] {name} must be [low, high] or a list of [low, high] pairs of finite numbers with low <= high, "
                        f"got {value!r}")
        return None
    return tuple((float(p[0]), float(p[1])) for p in pairs)
