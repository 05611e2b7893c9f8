"""The consensus rounds' codec (encode_round, decode_round) against the general one.

encode_round must write exactly encode's bytes, and decode_round must accept exactly what
decode(expect=Round, sender=...) accepts, with the same values, and reject the rest with a
ProtocolError: the fast path may not widen or narrow the protocol.
"""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deepteams.common.errors import ProtocolError
from deepteams.common.wire import VERSION, Round, decode, decode_round, encode, encode_round

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ints = st.integers(-2**63, 2**63 - 1)
small = st.integers(-2, 10**6)
nonfinite = st.sampled_from([math.nan, math.inf, -math.inf])


def _outcome_general(payload: bytes, sender: int):
    try:
        msg = decode(payload, None, expect=Round, sender=sender)
    except ProtocolError:
        return "rejected"
    assert isinstance(msg, Round)
    return msg.step, msg.round, msg.z


def _outcome_fast(payload: bytes, sender: int):
    try:
        return decode_round(payload, sender)
    except ProtocolError:
        return "rejected"


@given(sender=small, step=st.integers(-10, 10**6), seq=st.integers(0, 2**62),
       stamp=st.integers(0, 2**63 - 1), r=st.integers(0, 10**4),
       z=st.lists(finite, max_size=12).map(tuple))
@settings(max_examples=300, deadline=None)
def test_encode_round_writes_the_general_encoders_bytes(sender, step, seq, stamp, r, z) -> None:
    payload = encode_round(sender, step, seq, stamp, r, z)
    assert payload == encode(Round(sender, step, seq, stamp, round=r, z=z))
    assert decode_round(payload, sender) == (step, r, z)


# Anything msgpack can hold where a Round's fields go: wrong types, bools, non-finite floats,
# strings, nested lists, huge integers, too few or too many fields.
anything = st.one_of(ints, st.integers(2**63, 2**64 - 1), st.floats(), st.booleans(), st.none(),
                     st.text(max_size=3), st.binary(max_size=3),
                     st.lists(st.one_of(st.floats(), ints, st.booleans()), max_size=4))


@st.composite
def hostile(draw) -> tuple[bytes, int]:
    """A Round with up to two of its fields replaced by something else, in a list, a shorter
    or longer list, or not a list at all."""
    sender = draw(small)
    fields = [Round.TAG, VERSION, sender, draw(small), draw(small), draw(small), draw(small),
              draw(st.lists(finite, max_size=4))]
    wrong = [st.sampled_from([1, 3, "7", True, 7.0]),
             st.sampled_from([VERSION + 1, float(VERSION), True]),
             st.sampled_from([sender + 1, float(sender), str(sender), True]),
             anything, anything, anything, anything,
             st.one_of(anything, st.lists(st.one_of(finite, nonfinite, ints, st.booleans()),
                                          min_size=1, max_size=4))]
    for at in draw(st.lists(st.integers(0, 7), max_size=2, unique=True)):
        fields[at] = draw(wrong[at])
    shape = draw(st.sampled_from(["list", "list", "list", "cut", "extra", "map"]))
    if shape == "cut":
        fields = fields[:draw(st.integers(0, len(fields) - 1))]
    elif shape == "extra":
        fields = fields + draw(st.lists(anything, min_size=1, max_size=2))
    body = {"a": fields} if shape == "map" else fields
    return msgpack.packb(body, use_bin_type=True), sender


@given(hostile())
@settings(max_examples=600, deadline=None)
def test_decode_round_accepts_exactly_what_decode_accepts(case) -> None:
    payload, sender = case
    assert _outcome_fast(payload, sender) == _outcome_general(payload, sender)


@given(sender=small, z=st.lists(finite, min_size=1, max_size=4).map(tuple),
       at=st.integers(0, 200), byte=st.integers(0, 255), cut=st.integers(0, 200))
@settings(max_examples=600, deadline=None)
def test_decode_round_on_damaged_bytes_matches_decode(sender, z, at, byte, cut) -> None:
    good = encode_round(sender, 4, 9, 1_700_000_000_000_000_000, 3, z)
    flipped = bytearray(good)
    flipped[at % len(good)] = byte
    for payload in (bytes(flipped), good[:cut % len(good)], good + bytes([byte])):
        assert _outcome_fast(payload, sender) == _outcome_general(payload, sender)


def test_decode_round_rejects_what_decode_rejects_with_its_message() -> None:
    good = encode_round(5, 1, 2, 3, 0, (1.0, 2.0))
    with pytest.raises(ProtocolError, match="does not match the key's sender"):
        decode_round(good, 6)
    bad_z = msgpack.packb([Round.TAG, VERSION, 5, 1, 2, 3, 0, [1.0, float("nan")]])
    with pytest.raises(ProtocolError, match="field z"):
        decode_round(bad_z, 5)
    # what decode accepts in another form, decode_round accepts too (the general path)
    wide = msgpack.packb([Round.TAG, VERSION, 5, 1, 2, 3, 0, [1, 2.5], "a later field"])
    assert decode_round(wide, 5) == (1, 0, (1.0, 2.5))
