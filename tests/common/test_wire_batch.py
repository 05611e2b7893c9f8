"""A group's messages (Batch, BatchRegister): packed float64 rows on the wire, validated as
every other field (finite, the right type, the sender of the key)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from deepteams.common.errors import ProtocolError
from deepteams.common.wire import VERSION, Batch, BatchRegister, Keys, Shapes, decode, encode, packed

SH = Shapes(d_x=2, d_u=1, m=1)


def _batch(**kw) -> Batch:
    base = dict(count=3, x=np.arange(6.0), u_prev=np.array([0.5, -1.0, 2.0]), partial=(1.0, 2.0),
                slack=0.0, solve_ns=12)
    return Batch(4, 7, 1, 99, **{**base, **kw})


def test_a_batch_round_trips_bit_for_bit() -> None:
    x = np.random.default_rng(1).normal(size=6)
    back = decode(encode(_batch(x=x)), SH, expect=Batch, sender=4)
    assert back.count == 3 and back.partial == (1.0, 2.0)
    assert np.array_equal(packed(back.x, 3, 2, "x"), x.reshape(3, 2))
    assert back.x.tobytes() == x.tobytes()  # the same bits, not only close
    assert not back.x.flags.writeable  # a view of the payload: no one changes what was received


def test_a_batch_is_one_bin_per_array_not_a_list_of_floats() -> None:
    raw = msgpack.unpackb(encode(_batch()), raw=False)
    assert raw[:2] == [Batch.TAG, VERSION]
    assert isinstance(raw[7], bytes) and len(raw[7]) == 6 * 8


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_row_is_refused(bad) -> None:
    x = np.arange(6.0)
    x[4] = bad
    with pytest.raises(ProtocolError, match="field x: entries must be finite"):
        decode(encode(_batch(x=x)), SH, expect=Batch)


@pytest.mark.parametrize("value, what", [(b"\x00" * 7, "multiple of 8"), ([1.0] * 6, "packed float64"),
                                         ("abc", "packed float64"), (None, "packed float64")])
def test_a_field_that_is_not_packed_float64_is_refused(value, what) -> None:
    raw = msgpack.unpackb(encode(_batch()), raw=False)
    raw[7] = value
    with pytest.raises(ProtocolError, match=f"field x: .*{what}"):
        decode(msgpack.packb(raw, use_bin_type=True), SH, expect=Batch)


def test_rows_of_the_wrong_length_are_refused_by_packed() -> None:
    back = decode(encode(_batch()), SH, expect=Batch)
    with pytest.raises(ProtocolError, match=r"field x: expected 4 x 2 = 8 numbers, found 6"):
        packed(back.x, 4, 2, "x")


def test_a_batch_on_another_groups_key_is_refused() -> None:
    keys = Keys("r")
    assert keys.sender_of(keys.batch(4, 6)) == 4
    with pytest.raises(ProtocolError, match="sender 4 does not match the key's sender 7"):
        decode(encode(_batch()), SH, expect=Batch, sender=keys.sender_of(keys.batch(7, 9)))


def test_group_keys_parse_and_malformed_group_names_are_refused() -> None:
    keys = Keys("r")
    assert keys.group_of(keys.batch(0, 499)) == (0, 499)
    assert keys.group_of(keys.alive(Keys.group_name(10, 19))) == (10, 19)
    assert keys.group_of(keys.state(3)) is None and keys.group_of(keys.alive(3)) is None
    for name in ("5-4", "01-3", "a-b", "3-", "-3"):
        with pytest.raises(ProtocolError, match="not a group a-b"):
            keys.group_of(f"deepteams/r/group/{name}/batch")


def test_a_group_registration_round_trips() -> None:
    reg = BatchRegister(2, -1, 0, 5, count=2, alpha=np.array([1.0, 2.0]), c=np.array([1.0, 2.0]),
                        gamma=np.array([1.0, 1.0]), r=np.zeros(4), pid=123, epoch=0)
    back = decode(encode(reg), SH, expect=BatchRegister, sender=2)
    assert back.pid == 123 and np.array_equal(back.alpha, [1.0, 2.0]) and back.r.size == 4
