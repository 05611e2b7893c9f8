"""The recorder's fast path for the bulk of a run's traffic: the agents' States, decoded by msgspec.

A run of n agents sends n States per step and one Deep; the recorder spends most of its time per
State on decoding it (``deepteams.common.wire.decode``: msgpack, then a test per field in
Python, about 8 us on the 2-core machine of issue 27) and on its JSON mirror (about 4 us).
msgspec decodes the same msgpack array into a typed struct and validates it in C (about 1 us):
the tag and version, every header field an integer, each vector a list of exactly its length of
numbers within the float64 range (which NaN and the infinities are not), slack a finite number,
solve_ns an integer. It accepts a subset of what the wire's decoder accepts, with the same
values (integers in float fields become floats, as there); a State with trailing fields (a
newer version's) and anything else it refuses goes the general way (:func:`deepteams.common.wire.decode`),
which then accepts or rejects it and says why. So the protocol stays the wire's
(tests/broker/test_fastpath.py checks both on genuine and hostile payloads), the bytes on the
wire stay msgpack, and old recordings read as before.

A decoded State here is a :class:`FastState` struct with the State's field names (what the
derived channels read); :meth:`StateDecoder.mirror` is its JSON mirror, equal to what
``wire_json`` gives for the decoded State.
"""

from __future__ import annotations

import sys
from typing import Annotated, Any, Literal

import msgspec

from deepteams.common.wire import MAX_PAYLOAD, VERSION, Shapes, State

__all__ = ["StateDecoder", "state_decoder"]

_MAX = sys.float_info.max
Finite = Annotated[float, msgspec.Meta(ge=-_MAX, le=_MAX)]  # NaN compares false: refused too


def _struct(shapes: Shapes) -> type:
    """The msgspec struct of a State of these sizes (a msgpack array, fields in wire order)."""
    def vec(n: int) -> Any:
        return Annotated[list[Finite], msgspec.Meta(min_length=n, max_length=n)]

    namespace = {"__annotations__": {
        "tag": Literal[State.TAG], "version": Literal[VERSION], "sender": int, "step": int, "seq": int,
        "stamp_ns": int, "x": vec(shapes.d_x), "contrib": vec(shapes.m * shapes.d_x),
        "u_prev": vec(shapes.d_u), "slack": Finite, "solve_ns": int}}
    # No trailing fields: the wire ignores newer ones only within its limits (no maps, ext
    # types, oversized strings, arrays or bins), which msgspec would not apply to them.
    return msgspec.defstruct("FastState", [(k, v) for k, v in namespace["__annotations__"].items()],
                             array_like=True, frozen=True, forbid_unknown_fields=True)


class StateDecoder:
    """``decode(payload)``: the State as a struct, or None for anything else (then use the wire's
    decoder); ``mirror(st)``: its JSON mirror."""

    def __init__(self, shapes: Shapes) -> None:
        self._decoder = msgspec.msgpack.Decoder(_struct(shapes))

    def decode(self, payload: bytes) -> Any | None:
        if len(payload) > MAX_PAYLOAD:  # the wire's cap, before anything is parsed
            return None
        try:
            return self._decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return None

    @staticmethod
    def mirror(st: Any) -> dict[str, Any]:
        """``wire_json(decode(payload))`` of the same payload (``orjson.dumps`` of it: the same
        bytes)."""
        return {"type": "State", "version": VERSION, "sender": st.sender, "step": st.step,
                "seq": st.seq, "stamp_ns": st.stamp_ns, "x": st.x, "contrib": st.contrib,
                "u_prev": st.u_prev, "slack": st.slack, "solve_ns": st.solve_ns}


def state_decoder(shapes: Shapes | None) -> StateDecoder | None:
    """The fast State decoder of a run whose sizes are all known (d_x, d_u and m), else None."""
    if shapes is None or not (shapes.d_x and shapes.d_u and shapes.m):
        return None
    return StateDecoder(shapes)
