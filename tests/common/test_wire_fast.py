"""wire's generated fast paths (common/wire/fast.py) against the general codec.

encode must write the bytes of the protocol's array built field by field here, and decode with
the fast path must give, on valid and on hostile input, exactly what decode without it gives:
the same message or the same ProtocolError.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deepteams.common.errors import ProtocolError
from deepteams.common.wire import MESSAGE_TYPES, VERSION, Shapes, State, decode, encode
from deepteams.common.wire import codec as wire
from deepteams.common.wire import fast as wirefast

SH = Shapes(d_x=2, d_u=3, m=2, d_z=2)
# vectors longer than wirefast.UNROLL, d_z unchecked
WIDE = Shapes(d_x=11, d_u=1, m=1, d_z=0)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ints = st.integers(-2**63, 2**63 - 1)
LENGTHS = {"x": SH.d_x, "u": SH.d_u, "z": SH.d_z, "rows": SH.m * SH.d_x}
# The types with a fast path: a group's packed arrays ("f64") always take the general one
# (tests/common/test_wire_batch.py).
FAST_TYPES = [cls for cls in MESSAGE_TYPES.values() if "f64" not in cls.KINDS.values()]


def _value(kind: str, lengths: dict[str, int]):
    if kind == "int":
        return ints
    if kind == "float":
        return finite
    if kind == "str":
        return st.text(max_size=20)
    if kind == "floats":
        return st.lists(finite, max_size=6).map(tuple)
    n = lengths[kind]
    return st.lists(finite, min_size=max(n, 0), max_size=n if n >= 0 else 12).map(tuple)


def _message(cls, lengths=LENGTHS):
    header = dict(sender=st.integers(-2, 10**6), step=st.integers(-3, 10**6),
                  seq=st.integers(0, 2**62), stamp_ns=st.integers(0, 2**63 - 1))
    return st.builds(cls, **header, **{name: _value(kind, lengths) for name, kind in cls.KINDS.items()})


messages = st.one_of(*(_message(cls) for cls in FAST_TYPES))
wide_messages = st.one_of(*(_message(cls, {"x": 11, "u": 1, "z": -1, "rows": 11})
                            for cls in FAST_TYPES))


def _reference_bytes(msg) -> bytes:
    """The protocol's array, built field by field, packed by msgpack itself."""
    body = [list(v) if isinstance(v, tuple) else v for v in (getattr(msg, n) for n in msg.KINDS)]
    return msgpack.packb([msg.TAG, VERSION, msg.sender, msg.step, msg.seq, msg.stamp_ns, *body],
                         use_bin_type=True)


def _general(payload: bytes, shapes, cls, sender):
    """decode with the fast path of ``cls`` switched off: the general codec's answer."""
    key = (cls, shapes)
    saved = wire._FAST.get(key, wire._UNSET)
    wire._FAST[key] = None
    try:
        return _outcome(payload, shapes, cls, sender)
    finally:
        if saved is wire._UNSET:
            del wire._FAST[key]
        else:
            wire._FAST[key] = saved


def _outcome(payload: bytes, shapes, cls, sender):
    try:
        return decode(payload, shapes, expect=cls, sender=sender)
    except ProtocolError as exc:
        return f"rejected: {exc}"


@given(messages)
@settings(max_examples=400, deadline=None)
def test_encode_writes_the_protocols_array_and_decode_returns_the_message(msg) -> None:
    payload = encode(msg)
    assert payload == _reference_bytes(msg)
    for shapes in (SH, None):
        assert decode(payload, shapes, expect=type(msg), sender=msg.sender) == msg
        assert _general(payload, shapes, type(msg), msg.sender) == msg


@given(wide_messages)
@settings(max_examples=200, deadline=None)
def test_long_vectors_and_unchecked_lengths_decode_as_the_general_codec(msg) -> None:
    payload = encode(msg)
    assert payload == _reference_bytes(msg)
    assert decode(payload, WIDE, expect=type(msg)) == msg == _general(payload, WIDE, type(msg), None)


anything = st.one_of(ints, st.integers(2**63, 2**64 - 1), st.floats(), st.booleans(), st.none(),
                     st.text(max_size=3), st.lists(st.one_of(st.floats(), ints, st.booleans()), max_size=4))
nonfinite = st.sampled_from([math.nan, math.inf, -math.inf])


@st.composite
def hostile(draw):
    wide = draw(st.booleans())
    msg = draw(wide_messages if wide else messages)
    raw = msgpack.unpackb(encode(msg))
    for at in draw(st.lists(st.integers(2, len(raw) - 1), max_size=2, unique=True)):
        old = raw[at]
        if isinstance(old, list) and old:  # one bad entry of the right length, or a length off
            bad = draw(st.one_of(nonfinite, ints, st.booleans(), st.none()))
            k = draw(st.integers(0, len(old) - 1))
            raw[at] = draw(st.sampled_from([[*old[:k], bad, *old[k + 1:]], [*old, 1.0], old[:-1],
                                            draw(anything)]))
        elif isinstance(old, float):
            raw[at] = draw(st.one_of(nonfinite, ints, st.booleans(), anything))
        else:
            raw[at] = draw(anything)
    shape = draw(st.sampled_from(["list", "list", "list", "cut", "extra"]))
    if shape == "cut":
        raw = raw[:draw(st.integers(6, len(raw) - 1))]
    elif shape == "extra":
        raw = raw + draw(st.lists(anything, min_size=1, max_size=2))
    sender = draw(st.sampled_from([msg.sender, msg.sender + 1, None]))
    shapes = WIDE if wide else draw(st.sampled_from([SH, None]))
    return msgpack.packb(raw, use_bin_type=True), shapes, type(msg), sender


@given(hostile())
@settings(max_examples=1500, deadline=None)
def test_decode_with_the_fast_path_answers_as_the_general_codec(case) -> None:
    payload, shapes, cls, sender = case
    assert _outcome(payload, shapes, cls, sender) == _general(payload, shapes, cls, sender)


@pytest.mark.parametrize("cls", FAST_TYPES)
def test_the_fast_decoder_takes_what_encode_writes(cls) -> None:
    """Else the tests above would pass with a fast path that never answers."""
    fast = wirefast.decoder(cls, wire._spec(cls, SH))
    assert fast is not None
    sample = {"int": 7, "float": 0.5, "str": "s", "floats": (0.25, 0.75)}
    msg = cls(1, 2, 3, 4, **{name: sample.get(kind) or tuple(0.5 * k for k in range(LENGTHS[kind]))
                             for name, kind in cls.KINDS.items()})
    assert fast(msgpack.unpackb(encode(msg))) == msg
    assert fast(msgpack.unpackb(encode(msg)) + [1]) is None  # a later field: the general path


BAD = {"int": [True, 1.0, "1", None, 2**64 - 1, [1]],
       "float": [math.nan, math.inf, -math.inf, True, 1, "1.0", None, [1.0]],
       "str": [1, None, b"s", "s" * 16385, ["s"]],
       "vec": [[math.nan], [math.inf, 1.0], [True], [1], [None], "v", None, 1.0]}


@pytest.mark.parametrize("cls", FAST_TYPES)
def test_each_field_replaced_by_each_bad_value_answers_as_the_general_codec(cls) -> None:
    """Every field of every type, one bad value at a time: in place of one entry of a vector
    (its length kept), of the whole vector, of a number or a string."""
    sample = {"int": 7, "float": 0.5, "str": "s", "floats": (0.25, 0.75, 1.25)}
    msg = cls(1, 2, 3, 4, **{name: sample.get(kind) or tuple(0.5 * k for k in range(LENGTHS[kind]))
                             for name, kind in cls.KINDS.items()})
    good = msgpack.unpackb(encode(msg))
    cases = 0
    for at, kind in enumerate(["int"] * 4 + [k if k in BAD else "vec" for k in cls.KINDS.values()]):
        old = good[at + 2]
        values = list(BAD[kind])
        if isinstance(old, list):
            values += [[*old[:k], bad[0], *old[k + 1:]] for k in range(len(old)) for bad in BAD["vec"][:5]]
        for value in values:
            raw = list(good)
            raw[at + 2] = value
            payload = msgpack.packb(raw, use_bin_type=True)
            for shapes in (SH, None):
                assert _outcome(payload, shapes, cls, None) == _general(payload, shapes, cls, None), \
                    (cls.__name__, at, value)
                cases += 1
    assert cases > 40


def _encode_field_by_field(msg) -> bytes:
    """The encoder before the generated one (its loop over the fields), for inputs that need
    converting: numpy vectors and integers, ints in float fields."""
    body = []
    for name, kind in msg.KINDS.items():
        value = getattr(msg, name)
        if kind in ("x", "u", "z", "rows", "floats"):
            value = np.asarray(value, dtype=float).reshape(-1).tolist()
        elif kind == "float":
            value = float(value)
        elif kind == "int":
            value = int(value)
        body.append(value)
    return msgpack.packb([msg.TAG, VERSION, int(msg.sender), int(msg.step), int(msg.seq),
                          int(msg.stamp_ns), *body], use_bin_type=True)


@pytest.mark.parametrize("cls", FAST_TYPES)
def test_encode_converts_numpy_and_ints_as_the_field_loop_did(cls) -> None:
    sample = {"int": np.int64(7), "float": 3, "str": "s", "floats": np.array([0.25, 1.0])}
    msg = cls(np.int64(1), np.int32(2), 3, np.uint64(4),
              **{name: sample[kind] if kind in sample else np.arange(LENGTHS[kind], dtype=np.float32)
                 for name, kind in cls.KINDS.items()})
    assert encode(msg) == _encode_field_by_field(msg)
    back = decode(encode(msg), SH, expect=cls)
    assert back.sender == 1 and type(back.sender) is int


def test_rows_without_a_row_count_have_no_fast_decoder() -> None:
    """m = 0 with d_x set: rows of any number of d_x, which only the general path checks."""
    spec = wire._spec(State, Shapes(d_x=3, d_u=1, m=0))
    assert ("contrib", "slow", -1) in spec and wirefast.decoder(State, spec) is None
