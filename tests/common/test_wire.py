"""The wire protocol: round trips and hostile input (every failure is a ProtocolError)."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deepteams.common.errors import ProtocolError
from deepteams.common.wire import (
    MAX_PAYLOAD,
    VERSION,
    Control,
    Deep,
    Event,
    Keys,
    Params,
    Register,
    Report,
    Round,
    Shapes,
    State,
    decode,
    encode,
    rows,
)

SH = Shapes(d_x=2, d_u=2, m=1, d_z=3)
SH3 = Shapes(d_x=2, d_u=2, m=3)  # a structure with three aggregate rows
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec2 = st.tuples(finite, finite)
header = dict(sender=st.integers(-2, 10**6), step=st.integers(-1, 10**6),
              seq=st.integers(0, 2**62), stamp_ns=st.integers(0, 2**63 - 1))


@given(st.builds(State, **header, x=vec2, contrib=vec2, u_prev=vec2, slack=finite,
                 solve_ns=st.integers(0, 2**40)))
@settings(max_examples=200, deadline=None)
def test_state_round_trip_is_exact(msg: State) -> None:
    assert decode(encode(msg), SH) == msg


@pytest.mark.parametrize("msg", [
    Register(3, -1, 1, 5, alpha=90.0, c=(90.0,), gamma=90.0, r=(0.5, -1.0), pid=42),
    Params(-1, 0, 2, 6, n=10, public=(0.7, 1.0, 1.3, 0.0, 0.1)),
    Deep(-1, 4, 9, 7, xbar=(1.0, 2.0), X=(1.0, 2.0), s=(2.0, 2.0), live=10),
    Control(-2, -1, 1, 8, reason="interrupted"),
    Event(-1, 3, 4, 9, kind="straggled", agent=7, text="late"),
    Round(5, 3, 11, 10, round=7, z=(1.0, 2.0, 3.0)),
    Report(5, 99, 12, 11, published=100, bytes=9000, last_seq=12),
])
def test_every_type_round_trips(msg) -> None:
    assert decode(encode(msg), SH, expect=type(msg), sender=msg.sender) == msg


def _raw(*items) -> bytes:
    return msgpack.packb(list(items))


GOOD = State(1, 2, 3, 4, x=(1.0, 2.0), contrib=(1.0, 2.0), u_prev=(0.0, 0.0))


@pytest.mark.parametrize(("payload", "match"), [
    (b"\xc1\xff garbage", "msgpack"),
    (msgpack.packb({"a": 1}), "msgpack"),
    (msgpack.packb([1, 2]), "array"),
    (_raw(99, VERSION, 1, 2, 3, 4), "unknown message tag"),
    (_raw(3, VERSION + 1, 1, 2, 3, 4), "version"),
    (_raw(3, VERSION, "1", 2, 3, 4), "sender"),
    (_raw(3, VERSION, 1, 2, 3, 4, [1.0], [1.0, 2.0], [0.0, 0.0], 0.0, 0), "expected 2 numbers"),
    (_raw(3, VERSION, 1, 2, 3, 4, [math.nan, 1.0], [1.0, 2.0], [0.0, 0.0], 0.0, 0), "finite"),
    (_raw(3, VERSION, 1, 2, 3, 4, [math.inf, 1.0], [1.0, 2.0], [0.0, 0.0], 0.0, 0), "finite"),
    (_raw(3, VERSION, 1, 2, 3, 4, ["a", 1.0], [1.0, 2.0], [0.0, 0.0], 0.0, 0), "finite"),
    (_raw(3, VERSION, 1, 2, 3, 4, [1.0, 2.0], [1.0, 2.0], [0.0, 0.0], True, 0), "number"),
    (b"\x00" * (MAX_PAYLOAD + 1), "exceeds the cap"),
    (msgpack.packb([3, VERSION, 1, 2, 3, 4, "x" * 20000]), "msgpack"),
])
def test_hostile_payloads_raise_protocol_error(payload: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode(payload, SH)


def test_m_row_fields_round_trip_and_are_checked_against_the_structure() -> None:
    """State.contrib and Deep.X carry m rows of d_x numbers: m from the run's structure."""
    st3 = State(1, 2, 3, 4, x=(1.0, 2.0), contrib=(1.0, 2.0, 0.0, 0.0, 3.0, 4.0), u_prev=(0.0, 0.0))
    assert decode(encode(st3), SH3) == st3
    with pytest.raises(ProtocolError, match="expected 1 rows of 2 numbers, found 6"):
        decode(encode(st3), SH)
    d = Deep(-1, 0, 1, 0, xbar=(1.0, 2.0), X=(1.0, 2.0, 3.0, 4.0), s=(0.0, 0.0), live=2)
    with pytest.raises(ProtocolError, match="expected 3 rows of 2 numbers, found 4"):
        decode(encode(d), SH3)
    # A reader without the scenario checks only whole rows.
    assert decode(encode(d), Shapes(2, 2)) == d
    with pytest.raises(ProtocolError, match="rows of 2"):
        decode(encode(Deep(-1, 0, 1, 0, xbar=(1.0, 2.0), X=(1.0, 2.0, 3.0), s=(0.0, 0.0))), Shapes(2, 2))


@pytest.mark.parametrize("msg", [
    Register(3, -1, 1, 5, alpha=1.0, c=(1.0,), gamma=1.0, r=(0.5, -1.0), pid=42),
    Params(-1, 0, 2, 6, n=10, public=(0.7, 1.0, 1.3, 0.0, 0.1)),
    GOOD,
    Deep(-1, 4, 9, 7, xbar=(1.0, 2.0), X=(1.0, 2.0), s=(2.0, 2.0), live=10),
    Control(-2, -1, 1, 8, reason="finished"),
])
def test_a_message_without_its_fields_is_refused(msg) -> None:
    """Only the header (7 bytes for a Deep) used to decode with defaults and crash the receiver."""
    raw = msgpack.unpackb(encode(msg))
    for keep in range(6, len(raw)):
        with pytest.raises(ProtocolError, match="missing field"):
            decode(msgpack.packb(raw[:keep]), SH)
    assert decode(msgpack.packb(raw), SH) == msg


def test_a_boolean_is_not_a_protocol_version() -> None:
    raw = msgpack.unpackb(encode(GOOD))
    raw[1] = True
    with pytest.raises(ProtocolError, match="version"):
        decode(msgpack.packb(raw), SH)


@pytest.mark.parametrize(("payload", "match"), [
    (_raw(4, VERSION, -1, 3, 1, 0, [1.0, 2.0], [1.0, 2.0, 3.0], [2.0, 2.0], 4, []), "rows of 2"),
    (_raw(4, VERSION, -1, 3, 1, 0, [1.0, 2.0], [1.0, math.inf], [2.0, 2.0], 4, []), "finite"),
    (_raw(4, VERSION, -1, 3, 1, 0, [1.0, 2.0], [1.0, 2.0], [2.0, 2.0], 4, [0.0, math.nan]), "finite"),
    (_raw(2, VERSION, -1, 0, 1, 0, 10, 0, [1.0, math.nan], ""), "finite"),
    (_raw(2, VERSION, -1, 0, 1, 0, 10, 0, "1.0", ""), "list of numbers"),
    (_raw(2, VERSION, -1, 0, 1, 0, 10, 0, [1.0], 5), "string"),
    (_raw(1, VERSION, 2, -1, 1, 0, 1.0, [1.0], 1.0, [0.0, 0.0], 7, 1.5), "integer"),
])
def test_hostile_aggregate_fields_raise_protocol_error(payload: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode(payload, SH)


def test_rows_checks_the_stack_length() -> None:
    assert rows((1.0, 2.0, 3.0, 4.0), 2, 2, "X").tolist() == [[1.0, 2.0], [3.0, 4.0]]
    with pytest.raises(ProtocolError, match="expected 3 x 2 = 6 numbers, found 4"):
        rows((1.0, 2.0, 3.0, 4.0), 3, 2, "X")


def test_sender_must_match_key_and_type_must_match_channel() -> None:
    with pytest.raises(ProtocolError, match="does not match"):
        decode(encode(GOOD), SH, sender=2)
    with pytest.raises(ProtocolError, match="expected a Deep"):
        decode(encode(GOOD), SH, expect=Deep)


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_random_bytes_never_escape_as_other_errors(data: bytes) -> None:
    try:
        decode(data, SH)
    except ProtocolError:
        pass


def test_keys_are_built_and_parsed_in_one_place() -> None:
    k = Keys("r1")
    assert k.state(7) == "deepteams/r1/agent/7/state"
    assert k.deep == "deepteams/r1/cloud/deep"
    assert k.alive(3) == "deepteams/r1/alive/3"
    assert k.sender_of(k.state(7)) == 7 and k.sender_of(k.deep) == -1
    with pytest.raises(ProtocolError):
        k.sender_of("deepteams/other/agent/1/state")
    with pytest.raises(ProtocolError):
        k.sender_of("deepteams/r1/agent/x/state")
    with pytest.raises(ProtocolError):
        Keys("bad/run")


def test_unknown_event_sender_is_a_protocol_error() -> None:
    k = Keys("r1")
    assert k.sender_of("deepteams/r1/event/cloud") == -1
    assert k.sender_of("deepteams/r1/event/4") == 4
    with pytest.raises(ProtocolError):
        k.sender_of("deepteams/r1/event/somebody")


GENUINE = [
    Register(3, -1, 1, 5, alpha=90.0, c=(90.0,), gamma=90.0, r=(0.5, -1.0), pid=42, epoch=0),
    Params(-1, 0, 2, 6, n=10, epoch=0, public=(0.7, 1.0, 1.3, 0.0, 0.1)),
    GOOD,
    Deep(-1, 4, 9, 7, xbar=(1.0, 2.0), X=(1.0, 2.0), s=(2.0, 2.0), live=10),
    Control(-1, -1, 1, 8, reason="finished"),
    Event(-1, 3, 4, 9, kind="straggled", agent=7, text="late"),
    Round(5, 3, 11, 10, round=7, z=(1.0, 2.0, 3.0)),
    Report(5, 99, 12, 11, published=100, bytes=9000, last_seq=12, per_key="{}"),
]


def _mutations(rng, raw: list) -> list:
    """Truncations, and one field (header included) replaced by a value of another type,
    length or sign: what a buggy or hostile peer might send."""
    out = [raw[:k] for k in range(len(raw))]
    bad_values = [None, True, False, "x", b"\x00", -1, 2**70, 1.5, float("nan"), float("inf"), [], [1.0],
                  [1.0, 2.0, 3.0], ["a", "b"], [True, 1.0], {"a": 1}, [[1.0, 2.0]]]
    for _ in range(120):
        m = list(raw)
        j = int(rng.integers(0, len(m)))
        m[j] = bad_values[int(rng.integers(0, len(bad_values)))]
        out.append(m)
    return out


def _same_kind(a, b, kind: str) -> bool:
    """b is an acceptable value where a stood (a mutation that keeps the message valid)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return False
    if isinstance(a, list) and isinstance(b, list):
        finite = all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in b)
        # "floats": any length, the receiver checks it against its structure (TeamStructure).
        return finite and (kind == "floats" or len(a) == len(b))
    if isinstance(a, float) and isinstance(b, int | float):
        return math.isfinite(b)
    return type(a) is type(b)


def test_fuzzed_genuine_messages_are_refused_or_decode_to_valid_records() -> None:
    """10^4 truncated and mutated messages of every type: ProtocolError or a valid message,
    never another exception, and never a malformed message accepted."""
    import numpy as np

    rng = np.random.default_rng(7)
    cases = accepted = 0
    while cases < 10_000:
        for msg in GENUINE:
            raw = msgpack.unpackb(encode(msg))
            for m in _mutations(rng, raw):
                cases += 1
                try:
                    payload = msgpack.packb(m)
                except (TypeError, ValueError, OverflowError):
                    continue  # not even msgpack: nothing could send it
                try:
                    got = decode(payload, SH, expect=type(msg))
                except ProtocolError:
                    continue
                accepted += 1
                # Accepted: every field of the original's kind and length, the tag and version intact.
                assert len(m) == len(raw) and m[0] == raw[0] and m[1] == raw[1] and m[1] is not True
                kinds = ["int"] * 4 + list(type(msg).KINDS.values())
                assert all(_same_kind(a, b, k) for a, b, k in zip(raw[2:], m[2:], kinds, strict=True)), m
                assert decode(encode(got), SH, expect=type(msg)) == got
    assert cases >= 10_000 and accepted > 0
