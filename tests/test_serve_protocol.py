"""The live protocol's decoder: every bad message is a ProtocolError with its documented code, and nothing else escapes it."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from midle_cli.serve.protocol import CODES, Control, Describe, Dims, End, Hello, ProtocolError, Step, decode, encode, parse

DIMS = Dims(3, 3, 4)


def ndarray(values: list[float], dtype: str = "<f8") -> dict[str, object]:
    array = np.asarray(values, dtype=dtype)
    return {"__ndarray__": True, "data": array.tobytes(), "dtype": dtype, "shape": [len(values)]}


def parsed(message: dict[str, object], binary: bool = True) -> object:
    raw = msgpack.packb(message, use_bin_type=True) if binary else json.dumps(message)
    return parse(decode(raw), DIMS)


def test_a_step_decodes_from_msgpack_arrays_lists_and_json_to_the_same_float64_vectors() -> None:
    x, u_h = [0.1, -0.2, 1.0 / 3.0], [0.5, 0.0, -1e-300]
    from_arrays = parsed({"type": "step", "t": 4, "x": ndarray(x), "u_h": ndarray(u_h)})
    from_lists = parsed({"type": "step", "t": 4, "x": x, "u_h": u_h})
    from_json = parsed({"type": "step", "t": 4, "x": x, "u_h": u_h}, binary=False)
    for message in (from_arrays, from_lists, from_json):
        assert isinstance(message, Step) and message.t == 4 and message.theta is None
        assert message.x.dtype == np.float64 and message.x.tolist() == x and message.u_h.tolist() == u_h  # bit for bit
    as_float32 = parsed({"type": "step", "t": 0, "x": ndarray(x, "<f4"), "u_h": u_h})
    assert isinstance(as_float32, Step) and np.allclose(as_float32.x, x, atol=1e-7)


def test_every_message_type_parses_with_its_fields() -> None:
    hello = parsed({"type": "hello", "protocol": 1, "participant": "p01", "condition": "active-teaching/bias-x",
                    "theta_0": [0.1, 0.2, 0.0, 0.0], "seed": 7, "learner": "threshold", "x_0": [0.5, 0.0, -0.5]})
    assert isinstance(hello, Hello) and hello.participant == "p01" and hello.seed == 7 and hello.theta_0 is not None
    assert hello.x_0 is not None and hello.x_0.tolist() == [0.5, 0.0, -0.5]
    assert parsed({"type": "pause"}) == Control("pause") and parsed({"type": "stop"}) == Control("stop")
    assert isinstance(parsed({"type": "describe"}), Describe)
    end = parsed({"type": "end", "x": [0.0, 1.0, 2.0]})
    assert isinstance(end, End) and end.x is not None and end.x.tolist() == [0.0, 1.0, 2.0]
    assert parsed({"type": "end"}) == End(None)


@pytest.mark.parametrize(("message", "code", "match"), [
    ({"type": "step", "t": 0, "x": [0.0, 0.0], "u_h": [0.0, 0.0, 0.0]}, "bad_shape", r"step.x has 2 entries, expected 3"),
    ({"type": "step", "t": 0, "x": ndarray([0.0] * 4), "u_h": [0.0] * 3}, "bad_shape", r"step.x has shape \[4\], expected \[3\]"),
    ({"type": "step", "t": 0, "x": [0.0, math.nan, 0.0], "u_h": [0.0] * 3}, "non_finite", r"step.x\[1\] is nan"),
    ({"type": "step", "t": 0, "x": [0.0] * 3, "u_h": ndarray([0.0, math.inf, 0.0])}, "non_finite", r"step.u_h\[1\] is inf"),
    ({"type": "step", "t": 0, "x": [0.0, "a", 0.0], "u_h": [0.0] * 3}, "bad_message", r"step.x holds .*expected 3 numbers"),
    ({"type": "step", "t": 0, "x": [True, 0.0, 0.0], "u_h": [0.0] * 3}, "bad_message", r"expected 3 numbers"),
    ({"type": "step", "t": -1, "x": [0.0] * 3, "u_h": [0.0] * 3}, "bad_value", r"step.t is -1, expected 0 to"),
    ({"type": "step", "t": 1.5, "x": [0.0] * 3, "u_h": [0.0] * 3}, "bad_message", r"step.t is 1.5, expected an integer"),
    ({"type": "step", "x": [0.0] * 3, "u_h": [0.0] * 3}, "bad_message", r"step needs the field 't'"),
    ({"type": "step", "t": 0, "x": [0.0] * 3, "u_h": [0.0] * 3, "gain": 2}, "bad_message", r"step has unknown field\(s\) gain"),
    ({"type": "jump"}, "bad_message", r"message type is 'jump', expected one of describe, hello"),
    ({"participant": "p"}, "bad_message", r"message type is None"),
    ({"type": "hello", "participant": ""}, "bad_message", r"hello.participant is '', expected a non-empty string"),
    ({"type": "hello", "participant": "p" * 200}, "bad_value", r"at most 128 printable characters, got 200"),
    ({"type": "hello", "participant": "p\n"}, "bad_value", r"printable"),
    ({"type": "hello", "participant": "p", "protocol": 2}, "bad_value", r"hello.protocol is 2, this server speaks 1"),
    ({"type": "hello", "participant": "p", "seed": 2**40}, "bad_value", r"hello.seed is 1099511627776, expected 0 to"),
    ({"type": "hello", "participant": "p", "x_0": [0.0, 0.0]}, "bad_shape", r"hello.x_0 has 2 entries, expected 3"),
    ({"type": "hello", "participant": "p", "x_0": [0.0, math.nan, 0.0]}, "non_finite", r"hello.x_0\[1\] is nan"),
    ({"type": "step", "t": 0, "x": {"__ndarray__": True, "data": b"\x00" * 24, "dtype": "<i8", "shape": [3]}, "u_h": [0.0] * 3},
     "bad_message", r"ndarray dtype '<i8'"),
    ({"type": "step", "t": 0, "x": {"__ndarray__": True, "data": b"\x00" * 24, "dtype": "<f8", "shape": [1, 3]}, "u_h": [0.0] * 3},
     "bad_shape", r"expected one dimension"),
    ({"type": "step", "t": 0, "x": [10**400, 0.0, 0.0], "u_h": [0.0] * 3}, "non_finite", r"beyond the float64 range"),
])
def test_a_bad_field_is_named_with_its_code(message: dict[str, object], code: str, match: str) -> None:
    binary = not any(isinstance(v, list) and any(isinstance(e, int) and abs(e) > 2**64 for e in v) for v in message.values())
    with pytest.raises(ProtocolError, match=match) as caught:
        parsed(message, binary=binary)
    assert caught.value.code == code and code in CODES
    reply = caught.value.reply()
    assert reply["type"] == "error" and reply["code"] == code and reply["fatal"] is False


def test_undecodable_and_oversized_frames_are_answered_not_raised() -> None:
    for raw, code, match in ((b"\xc1", "bad_encoding", "not msgpack"), ("{not json", "bad_encoding", "not JSON"),
                             (msgpack.packb([1, 2]), "bad_message", "message is a list"), ("[1]", "bad_message", "message is a list"),
                             (b"\x00" * 70_000, "too_large", "70000 bytes is over the limit of 65536"),
                             ("[" * 10_000 + "]" * 10_000, "bad_encoding", "not JSON")):
        with pytest.raises(ProtocolError, match=match) as caught:
            decode(raw)
        assert caught.value.code == code


def test_replies_encode_vectors_as_ndarray_maps_in_msgpack_and_lists_in_json() -> None:
    reply = {"type": "action", "t": 3, "u": np.array([0.25, -1.0 / 3.0]), "theta_std": None}
    packed = msgpack.unpackb(encode(reply, binary=True), raw=False)
    assert packed["u"]["__ndarray__"] is True and np.frombuffer(packed["u"]["data"], "<f8").tolist() == [0.25, -1.0 / 3.0]
    assert json.loads(encode(reply, binary=False)) == {"type": "action", "t": 3, "u": [0.25, -1.0 / 3.0], "theta_std": None}


def test_the_fatal_codes_are_the_ones_that_end_a_session() -> None:
    assert ProtocolError("robot_failed", "x").fatal and ProtocolError("unauthorized", "x").fatal
    assert not ProtocolError("non_finite", "x").fatal and not ProtocolError("too_large", "x").fatal


JSONISH = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8) | st.binary(max_size=16),
                       lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5), max_leaves=20)
KEYS = st.sampled_from(["type", "t", "x", "u_h", "theta", "participant", "condition", "theta_0", "seed", "learner", "protocol", "x_0"])
MESSAGES = st.dictionaries(KEYS, JSONISH | st.sampled_from(["hello", "step", "end", "pause", "describe"]), max_size=6)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_any_bytes_decode_to_a_message_or_a_protocol_error(raw: bytes) -> None:
    try:
        parse(decode(raw), DIMS)
    except ProtocolError as exc:
        assert exc.code in CODES


@settings(max_examples=100, deadline=None)
@given(MESSAGES)
def test_fuzz_any_map_parses_or_is_a_protocol_error(message: dict[str, object]) -> None:
    try:
        raw = msgpack.packb(message, use_bin_type=True)
    except (OverflowError, ValueError):
        return  # an integer msgpack cannot carry: no client can send it
    try:
        out = parse(decode(raw), DIMS)
    except ProtocolError as exc:
        assert exc.code in CODES
        return
    for vector in (getattr(out, name, None) for name in ("x", "u_h", "theta", "theta_0", "x_0")):
        assert vector is None or (vector.dtype == np.float64 and np.isfinite(vector).all())
