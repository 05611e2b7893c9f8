"""The wire codec at its limits: the size cap is "more than MAX_PAYLOAD bytes", and a message is
checked field by field up to its last entry. Expected values are written out here."""

from __future__ import annotations

import math

import msgpack
import pytest

from deepteams.common.errors import ProtocolError
from deepteams.common.wire import MAX_PAYLOAD, VERSION, Shapes, State, decode, encode


def _reason(payload: bytes) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(payload)
    return str(info.value)


def test_the_cap_refuses_one_byte_more_than_max_payload_and_not_max_payload() -> None:
    assert MAX_PAYLOAD == 1 << 20
    # Neither is a message; only the longer one is refused for its size (the other is read,
    # and refused as what it is).
    assert "exceeds the cap" in _reason(b"\xc0" * (MAX_PAYLOAD + 1))
    assert "exceeds the cap" not in _reason(b"\xc0" * MAX_PAYLOAD)
    assert "exceeds the cap" not in _reason(b"\xc0" * (MAX_PAYLOAD - 1))


def _state(x: list, u_prev: list | None = None, slack=0.0) -> bytes:
    """A State written by hand: [tag, version, sender, step, seq, stamp, x, contrib, u_prev,
    slack, solve_ns], as the module docstring spells the array."""
    return msgpack.packb([State.TAG, VERSION, 2, 5, 6, 7, x, [0.5, 0.5], u_prev or [0.0, 0.0],
                          slack, 0])


SHAPES = Shapes(d_x=2, d_u=2, m=1)


def test_a_hand_written_state_decodes_to_its_numbers() -> None:
    msg = decode(_state([1.0, 2.0]), SHAPES, expect=State, sender=2)
    assert (msg.sender, msg.step, msg.seq, msg.stamp_ns) == (2, 5, 6, 7)
    assert msg.x == (1.0, 2.0) and msg.u_prev == (0.0, 0.0)
    assert encode(msg) == _state([1.0, 2.0])  # and encodes to the same bytes


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1.0", None, True, [1.0]])
@pytest.mark.parametrize("where", [0, 1])
def test_every_entry_of_a_vector_is_checked_up_to_the_last(bad, where: int) -> None:
    x = [1.0, 2.0]
    x[where] = bad
    with pytest.raises(ProtocolError):
        decode(_state(x), SHAPES, expect=State)
    with pytest.raises(ProtocolError):
        decode(_state([1.0, 2.0], [0.0, bad] if where else [bad, 0.0]), SHAPES, expect=State)


def test_an_integer_entry_is_read_as_a_float() -> None:
    msg = decode(_state([1, 2.0]), SHAPES, expect=State)
    assert msg.x == (1.0, 2.0) and all(type(v) is float for v in msg.x)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "0.0", None, True])
def test_a_number_field_must_be_a_finite_number(bad) -> None:
    with pytest.raises(ProtocolError, match="slack"):
        decode(_state([1.0, 2.0], slack=bad), SHAPES, expect=State)
    assert decode(_state([1.0, 2.0], slack=3), SHAPES, expect=State).slack == 3.0
