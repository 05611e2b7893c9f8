"""The recorder's msgspec path for States accepts only what the wire's decoder accepts, with the
same values and the same JSON mirror; everything else goes the wire's way (and is refused there
or decoded there). Genuine and hostile payloads."""

from __future__ import annotations

import math

import msgpack
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deepteams.broker.recording.fastpath import state_decoder
from deepteams.broker.recording.layout import wire_json
from deepteams.common.errors import ProtocolError
from deepteams.common.wire import VERSION, Shapes, State, decode, encode

SHAPES = Shapes(2, 2, 1)
FAST = state_decoder(SHAPES)
GOOD = [State.TAG, VERSION, 3, 5, 6, 1_700_000_000_000_000_000, [0.1, 0.2], [0.1, 0.2], [0.0, 0.0], 0.0, 12]

finite = st.floats(allow_nan=False, allow_infinity=False)
anything = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(),
                     st.text(max_size=3), st.binary(max_size=9), st.lists(st.floats(), max_size=3),
                     st.lists(st.integers(-3, 3), max_size=3))


def _same(payload: bytes) -> None:
    """If the fast path takes ``payload``, the wire's decoder takes it too, with equal fields."""
    got = FAST.decode(payload)
    try:
        want = decode(payload, SHAPES, expect=State)
    except ProtocolError:
        assert got is None, payload
        return
    if got is None:
        return  # the general way decodes it (e.g. an unusual but legal form)
    js = FAST.mirror(got)
    assert js == wire_json(want) and orjson.dumps(js) == orjson.dumps(wire_json(want))
    for name in ("sender", "step", "seq", "stamp_ns", "slack", "solve_ns"):
        g, w = getattr(got, name), getattr(want, name)
        assert g == w and type(g) is type(w)
    for name in ("x", "contrib", "u_prev"):
        assert tuple(getattr(got, name)) == getattr(want, name)


@settings(max_examples=300, deadline=None)
@given(x=st.lists(finite, min_size=2, max_size=2), c=st.lists(finite, min_size=2, max_size=2),
       u=st.lists(finite, min_size=2, max_size=2), slack=finite,
       ints=st.lists(st.integers(0, 2**63), min_size=5, max_size=5))
def test_genuine_states_take_the_fast_path(x, c, u, slack, ints) -> None:
    payload = encode(State(ints[0], ints[1], ints[2], ints[3], x=tuple(x), contrib=tuple(c), u_prev=tuple(u),
                           slack=slack, solve_ns=ints[4]))
    assert FAST.decode(payload) is not None
    _same(payload)


@settings(max_examples=600, deadline=None)
@given(where=st.integers(0, len(GOOD) + 1), value=anything, extra=st.booleans())
def test_hostile_states_are_never_taken_unless_the_wire_takes_them(where, value, extra) -> None:
    raw = list(GOOD)
    if where < len(raw):
        raw[where] = value
    elif where == len(raw):
        raw = raw[:-1]  # a field missing
    if extra:
        raw.append(value)  # a newer trailing field: ignored by both
    _same(msgpack.packb(raw, use_bin_type=True))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, True])
def test_nan_infinity_and_bools_are_refused_by_both(bad) -> None:
    for where in (6, 9):
        raw = list(GOOD)
        raw[where] = [bad, 0.0] if where == 6 else bad
        payload = msgpack.packb(raw)
        assert FAST.decode(payload) is None
        with pytest.raises(ProtocolError):
            decode(payload, SHAPES, expect=State)


def test_no_fast_path_without_all_sizes() -> None:
    assert state_decoder(None) is None and state_decoder(Shapes(2, 2)) is None


@pytest.mark.parametrize("trailing", [{"a": 1}, "s" * 20000, list(range(70000)),
                                      msgpack.ExtType(1, b"x"), b"\0" * (2 << 20)],
                         ids=["map", "long-str", "long-array", "ext", "huge-bin"])
def test_trailing_values_the_wire_refuses_are_not_taken(trailing) -> None:
    """The wire ignores a newer trailing field only within its limits; msgspec would ignore any."""
    payload = msgpack.packb([*GOOD, trailing], use_bin_type=True)
    with pytest.raises(ProtocolError):
        decode(payload, SHAPES, expect=State)
    assert FAST.decode(payload) is None
    assert FAST.decode(msgpack.packb([*GOOD, 7], use_bin_type=True)) is None  # the wire's way
    _same(msgpack.packb([*GOOD, 7], use_bin_type=True))
