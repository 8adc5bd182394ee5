"""The live protocol's messages: decoding with size, type, shape and finiteness checks, and encoding of replies.

A message is a map with a ``type``. Binary frames are msgpack, text frames (and ``--stdio`` lines)
JSON; a reply goes back in the encoding of the message it answers. A vector is a list of numbers
or, in msgpack, a numpy array as a map ``{"__ndarray__": true, "data": bytes, "dtype": "<f8",
"shape": [k]}`` (the form msgpack-numpy clients such as openpi's send). Everything a client can
get wrong raises a ``ProtocolError`` whose ``code`` is one of ``CODES``; the server answers it with
an ``error`` reply and, unless the error is fatal, the session goes on. docs/live.md lists them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import msgpack
import numpy as np

PROTOCOL = 1
"""The protocol version a hello may name (``"protocol": 1``) and ready carries."""
MAX_MESSAGE_BYTES = 64 * 1024
"""Largest message accepted by default (a step of the arm is about 200 bytes)."""
MAX_TEXT = 128
"""Longest participant, condition or learner string, in characters."""
MAX_STEPS = 1_000_000
"""Largest step index t of a session (a day at 10 Hz)."""
MAX_SEED = 2**32 - 1

CODES = {
    "too_large": "the message is longer than the server's limit (--max-message-bytes); over WebSocket the connection is closed with 1009",
    "bad_encoding": "not msgpack (binary frame) or JSON (text frame, stdio line), or nested too deeply",
    "bad_message": "not a map, an unknown type, a missing or unknown field, or a field of the wrong type",
    "bad_shape": "a vector that is not one-dimensional or does not have the task's size",
    "non_finite": "a NaN or infinite number",
    "bad_value": "a value out of its range (theta_0 outside the task's bounds, a negative t or seed)",
    "bad_state": "a message the session cannot take now: a step before hello, a second hello, t out of order, a step after stop",
    "unauthorized": "no or a wrong token (WebSocket handshake, answered with HTTP 401 before any message)",
    "robot_failed": "the robot's policy or belief failed on this step; the session ends, the server goes on",
    "server_failed": "the server could not open or record the session (a policy removed, a disk full); the session ends",
}
"""Every error code an ``error`` reply may carry, and what it means."""
FATAL = frozenset({"unauthorized", "robot_failed", "server_failed"})
"""Codes after which the session does not go on."""


class ProtocolError(Exception):
    """A message the server cannot take: ``code`` (one of CODES) and a one-line message naming the field, expected and got."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code

    @property
    def fatal(self) -> bool:
        """Whether the session ends with this error."""
        return self.code in FATAL

    def reply(self) -> dict[str, Any]:
        """The ``error`` reply that answers it."""
        return {"type": "error", "code": self.code, "message": str(self), "fatal": self.fatal}


class Dims(NamedTuple):
    """The task's sizes every vector is checked against: state n, command m, theta d."""

    n: int
    m: int
    d: int


@dataclass(frozen=True)
class Hello:
    """Opens a session: who the person is, the study condition, an optional prior theta_0 and seed."""

    participant: str
    condition: str = ""
    theta_0: np.ndarray | None = None  # (d,) the person's prior, where the lab has one (static-assist robots act on it)
    seed: int | None = None  # seeds the robot's own random draws (a planner's samples); also recorded
    learner: str | None = None  # simulated participants only: their learner family, recorded
    x_0: np.ndarray | None = None  # (n,) the state the session will start from, where the lab knows it (a planner plans ahead)


@dataclass(frozen=True)
class Step:
    """One control step: the state x_t and the person's command uH_t."""

    t: int
    x: np.ndarray  # (n,)
    u_h: np.ndarray  # (m,)
    theta: np.ndarray | None = None  # (d,) simulated participants only: their true theta_t, recorded, never shown to the robot


@dataclass(frozen=True)
class Control:
    """pause, resume or stop."""

    kind: str


@dataclass(frozen=True)
class End:
    """Ends a session; the final state x_T completes the last step's frame."""

    x: np.ndarray | None = None  # (n,)


@dataclass(frozen=True)
class Describe:
    """Asks what the server serves (the task, its sizes, the policy) without opening a session."""


Message = Hello | Step | Control | End | Describe
FIELDS = {"describe": {"type"}, "hello": {"type", "protocol", "participant", "condition", "theta_0", "seed", "learner", "x_0"},
          "step": {"type", "t", "x", "u_h", "theta"}, "pause": {"type"}, "resume": {"type"}, "stop": {"type"},
          "end": {"type", "x"}}
NDARRAY_DTYPES = {"<f8": "<f8", "float64": "<f8", "f8": "<f8", "<f4": "<f4", "float32": "<f4", "f4": "<f4"}


def decode(raw: bytes | str, limit: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """The map a frame holds: msgpack for bytes, JSON for text; too_large or bad_encoding otherwise."""
    size = len(raw) if isinstance(raw, bytes) else len(raw.encode("utf-8", "surrogatepass"))
    if size > limit:
        raise ProtocolError("too_large", f"message of {size} bytes is over the limit of {limit}; fix: send one step per message")
    try:
        if isinstance(raw, bytes):
            obj = msgpack.unpackb(raw, raw=False, strict_map_key=True, use_list=True)
        else:
            obj = json.loads(raw)
    except (ValueError, TypeError, RecursionError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        kind = "msgpack" if isinstance(raw, bytes) else "JSON"
        raise ProtocolError("bad_encoding", f"message is not {kind} ({type(exc).__name__}: {str(exc)[:80]}); "
                                            "fix: binary frames in msgpack, text frames in JSON") from None
    if not isinstance(obj, dict):
        raise ProtocolError("bad_message", f"message is a {type(obj).__name__}, expected a map with a 'type'")
    return obj


def parse(obj: dict[str, Any], dims: Dims) -> Message:
    """The typed message of a decoded map, every field checked against the task's sizes."""
    kind = obj.get("type")
    if not isinstance(kind, str) or kind not in FIELDS:
        raise ProtocolError("bad_message", f"message type is {_show(kind)}, expected one of {', '.join(FIELDS)}")
    unknown = sorted(str(k) for k in obj if k not in FIELDS[kind])
    if unknown:
        raise ProtocolError("bad_message", f"{kind} has unknown field(s) {', '.join(unknown)[:120]}; "
                                           f"its fields: {', '.join(sorted(FIELDS[kind] - {'type'}))}")
    if kind == "hello":
        return _hello(obj, dims)
    if kind == "step":
        theta = None if obj.get("theta") is None else vector(obj["theta"], "step.theta", dims.d)
        return Step(_integer(obj, "step", "t", MAX_STEPS), vector(_required(obj, "step", "x"), "step.x", dims.n),
                    vector(_required(obj, "step", "u_h"), "step.u_h", dims.m), theta)
    if kind == "end":
        return End(None if obj.get("x") is None else vector(obj["x"], "end.x", dims.n))
    return Describe() if kind == "describe" else Control(kind)


def _hello(obj: dict[str, Any], dims: Dims) -> Hello:
    if obj.get("protocol", PROTOCOL) != PROTOCOL:
        raise ProtocolError("bad_value", f"hello.protocol is {_show(obj.get('protocol'))}, this server speaks {PROTOCOL}")
    participant = _text(obj, "participant", required=True)
    theta_0 = None if obj.get("theta_0") is None else vector(obj["theta_0"], "hello.theta_0", dims.d)
    seed = None if obj.get("seed") is None else _integer(obj, "hello", "seed", MAX_SEED)
    x_0 = None if obj.get("x_0") is None else vector(obj["x_0"], "hello.x_0", dims.n)
    return Hello(participant or "", _text(obj, "condition") or "", theta_0, seed, _text(obj, "learner"), x_0)


def _required(obj: dict[str, Any], kind: str, field: str) -> Any:
    if obj.get(field) is None:
        raise ProtocolError("bad_message", f"{kind} needs the field '{field}'")
    return obj[field]


def _integer(obj: dict[str, Any], kind: str, field: str, high: int) -> int:
    value = _required(obj, kind, field)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError("bad_message", f"{kind}.{field} is {_show(value)}, expected an integer")
    if not 0 <= value <= high:
        raise ProtocolError("bad_value", f"{kind}.{field} is {value}, expected 0 to {high}")
    return value


def _text(obj: dict[str, Any], field: str, required: bool = False) -> str | None:
    value = obj.get(field)
    if value is None and not required:
        return None
    if not isinstance(value, str) or (required and not value):
        raise ProtocolError("bad_message", f"hello.{field} is {_show(value)}, expected a{' non-empty' if required else ''} string")
    if len(value) > MAX_TEXT or not value.isprintable():
        raise ProtocolError("bad_value", f"hello.{field} must be at most {MAX_TEXT} printable characters, got {len(value)} characters")
    return value


def vector(value: Any, field: str, size: int) -> np.ndarray:
    """A vector field as float64 (size,): a list of numbers or an ndarray map; bad_shape, non_finite or bad_message otherwise."""
    if isinstance(value, dict):
        array = _ndarray(value, field)
    elif isinstance(value, list):
        if len(value) != size:
            raise ProtocolError("bad_shape", f"{field} has {len(value)} entries, expected {size}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ProtocolError("bad_message", f"{field} holds {_show(value)}, expected {size} numbers")
        try:
            array = np.asarray(value, dtype=np.float64)
        except OverflowError:  # an integer beyond float64
            raise ProtocolError("non_finite", f"{field} holds an integer beyond the float64 range") from None
    else:
        raise ProtocolError("bad_message", f"{field} is {_show(value)}, expected a list of {size} numbers")
    if array.shape != (size,):
        raise ProtocolError("bad_shape", f"{field} has shape {list(array.shape)}, expected [{size}]")
    bad = [i for i, v in enumerate(array.tolist()) if not math.isfinite(v)]
    if bad:
        raise ProtocolError("non_finite", f"{field}[{bad[0]}] is {array[bad[0]]}, expected a finite number")
    return array


def _ndarray(value: dict[str, Any], field: str) -> np.ndarray:
    """An array sent as msgpack-numpy's map: float32/float64 little-endian bytes of a 1-D shape."""
    keys = {"__ndarray__", "data", "dtype", "shape"}
    if set(value) != keys or value["__ndarray__"] is not True:
        raise ProtocolError("bad_message", f"{field} is a map, expected a list of numbers or an ndarray map with keys {sorted(keys)}")
    dtype, data, shape = NDARRAY_DTYPES.get(value["dtype"]) if isinstance(value["dtype"], str) else None, value["data"], value["shape"]
    if dtype is None or not isinstance(data, bytes):
        raise ProtocolError("bad_message", f"{field}: ndarray dtype {_show(value['dtype'])} with {type(data).__name__} data, "
                                           "expected float64 or float32 bytes")
    if not isinstance(shape, list) or not all(isinstance(k, int) and not isinstance(k, bool) and k >= 0 for k in shape):
        raise ProtocolError("bad_message", f"{field}: ndarray shape {_show(shape)}, expected a list of sizes")
    if len(shape) != 1 or len(data) != shape[0] * np.dtype(dtype).itemsize:
        raise ProtocolError("bad_shape", f"{field}: ndarray of shape {shape[:4]} with {len(data)} bytes, expected one dimension")
    return np.frombuffer(data, dtype=dtype).astype(np.float64)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def encode(reply: dict[str, Any], binary: bool) -> bytes | str:
    """A reply in msgpack (``binary``, vectors as ndarray maps) or JSON (vectors as lists)."""
    if binary:
        packed: bytes = msgpack.packb({k: _packable(v) for k, v in reply.items()}, use_bin_type=True)
        return packed
    return json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in reply.items()}, separators=(",", ":"))


def _packable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value, dtype="<f8")
        return {"__ndarray__": True, "data": array.tobytes(), "dtype": "<f8", "shape": list(array.shape)}
    return value
