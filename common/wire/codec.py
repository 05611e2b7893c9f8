"""The msgpack codec of the wire protocol: the only module that imports msgpack.

Decoding validates everything before anything is used: a size cap before unpacking, the tag and
version, every field's type, vector lengths for this scenario, finite numbers, and that the
sender matches the key the message came on. Failures raise :class:`ProtocolError`.
"""

from __future__ import annotations

import math
import threading
from typing import Any, cast

import msgpack
import numpy as np

from deepteams.common.errors import ProtocolError
from deepteams.common.wire.fast import decoder as fast_decoder
from deepteams.common.wire.fast import encoder as fast_encoder
from deepteams.common.wire.messages import (
    _HEADER,
    CLOUD,
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    VERSION,
    Control,
    Message,
    Round,
    Shapes,
)

__all__ = ["encode", "decode", "encode_round", "decode_round", "message_id", "rows", "packed", "is_stop"]

def _vec(v: Any) -> list[float]:
    if type(v) is tuple and all(type(a) is float for a in v):
        return list(v)  # already flat Python floats (every decoded message)
    return np.asarray(v, dtype=float).reshape(-1).tolist()


def _f64(v: Any) -> bytes:
    return np.ascontiguousarray(v, dtype="<f8").reshape(-1).tobytes()


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg``: ``[tag, version, sender, step, seq, stamp_ns, *fields]``,
    vectors as lists of floats, "float" fields as floats and "int" fields as ints."""
    cls = type(msg)
    fields_of = _ENCODERS.get(cls)
    if fields_of is None:  # the type's fields in one expression (common/wire/fast.py)
        fields_of = _ENCODERS[cls] = fast_encoder(cls, _vec, cls.TAG, VERSION, _f64)
    return _packer().pack(fields_of(msg))


_PACKERS = threading.local()
_ENCODERS: dict[type, Any] = {}


def _packer() -> msgpack.Packer:
    """This thread's Packer (one is not thread-safe; packb would build one per call)."""
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    return packer


def _check(kind: str, value: Any, name: str, shapes: Shapes | None) -> Any:
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(f"field {name}: expected an integer, found {type(value).__name__}")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProtocolError(f"field {name}: expected a number, found {type(value).__name__}")
        if not math.isfinite(value):
            raise ProtocolError(f"field {name}: not a finite number")
        return float(value)
    if kind == "str":
        if not isinstance(value, str) or len(value) > 16384:
            raise ProtocolError(f"field {name}: expected a string of at most 16384 characters")
        return value
    if kind == "f64":
        if not isinstance(value, bytes) or len(value) % 8:
            raise ProtocolError(f"field {name}: expected packed float64 numbers (bytes, a multiple of 8)")
        arr = np.frombuffer(value, dtype="<f8")
        if not np.isfinite(arr).all():
            raise ProtocolError(f"field {name}: entries must be finite numbers")
        return arr
    # vectors
    if not isinstance(value, list):
        raise ProtocolError(f"field {name}: expected a list of numbers")
    if shapes is not None and kind == "rows":
        want = shapes.m * shapes.d_x
        if want and len(value) != want:
            raise ProtocolError(f"field {name}: expected {shapes.m} rows of {shapes.d_x} numbers, "
                                f"found {len(value)} numbers")
        if not want and shapes.d_x and len(value) % shapes.d_x:
            raise ProtocolError(f"field {name}: expected rows of {shapes.d_x} numbers, found {len(value)}")
    elif shapes is not None and kind != "floats":
        want = {"x": shapes.d_x, "u": shapes.d_u, "z": shapes.d_z}[kind]
        if want and len(value) != want:
            raise ProtocolError(f"field {name}: expected {want} numbers, found {len(value)}")
    if all(type(a) is float for a in value) and all(map(math.isfinite, value)):
        return tuple(value)  # what encode writes: the common case, checked in two C-level passes
    out = []
    for a in value:
        if isinstance(a, bool) or not isinstance(a, int | float) or not math.isfinite(a):
            raise ProtocolError(f"field {name}: entries must be finite numbers")
        out.append(float(a))
    return tuple(out)


_SPECS: dict[tuple[type, Shapes | None], tuple[tuple[str, str, int], ...]] = {}
_FAST: dict[tuple[type, Shapes | None], Any] = {}
_UNSET = object()


def _spec(cls: type[Message], shapes: Shapes | None) -> tuple[tuple[str, str, int], ...]:
    """(name, fast kind, length) per field of ``cls`` for :func:`decode`'s first test: kind
    "vec" for a vector whose length is ``length`` (-1: any), "slow" where only :func:`_check`
    decides (rows without a row count), else the field's own kind."""
    spec = _SPECS.get((cls, shapes))
    if spec is None:
        out = []
        for name, kind in cls.KINDS.items():
            want = -1
            if kind == "f64":
                kind = "slow"  # packed arrays: only _check decodes them
            elif kind in ("x", "u", "z", "rows", "floats"):
                if shapes is not None and kind == "rows":
                    want = shapes.m * shapes.d_x
                    kind = "vec" if want or not shapes.d_x else "slow"
                    want = want or -1
                elif shapes is not None and kind != "floats":
                    want = {"x": shapes.d_x, "u": shapes.d_u, "z": shapes.d_z}[kind] or -1
                    kind = "vec"
                else:
                    kind = "vec"
            out.append((name, kind, want))
        spec = _SPECS[(cls, shapes)] = tuple(out)
    return spec


def decode(payload: bytes, shapes: Shapes | None = None, *, expect: type[Message] | None = None,
           sender: int | None = None) -> Message:
    """Validate and decode one message; raise ProtocolError on anything unexpected."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds the cap of {MAX_PAYLOAD}")
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                              max_bin_len=MAX_PAYLOAD, max_ext_len=0, max_map_len=0,
                              max_str_len=1 << 14, max_array_len=1 << 16)
    except Exception as exc:  # msgpack raises many types on hostile input
        raise ProtocolError(f"not a msgpack message: {type(exc).__name__}: {exc}") from exc
    if not isinstance(raw, list) or len(raw) < 6:
        raise ProtocolError("expected an array [tag, version, sender, step, seq, stamp, ...]")
    tag, version = raw[0], raw[1]
    cls = MESSAGE_TYPES.get(tag) if isinstance(tag, int) and not isinstance(tag, bool) else None
    if cls is None:
        raise ProtocolError(f"unknown message tag {tag!r}")
    if isinstance(version, bool) or version != VERSION:
        raise ProtocolError(f"protocol version {version!r} not supported (this is {VERSION})")
    if expect is not None and cls is not expect:
        raise ProtocolError(f"expected a {expect.__name__} message here, got {cls.__name__}")
    fast = _FAST.get((cls, shapes), _UNSET)
    if fast is _UNSET:
        fast = _FAST[(cls, shapes)] = fast_decoder(cls, _spec(cls, shapes))
    msg = fast(raw) if fast is not None else None
    if msg is not None:  # what encode writes, in one test (common/wire/fast.py)
        if sender is not None and msg.sender != sender:
            raise ProtocolError(f"sender {msg.sender} does not match the key's sender {sender}")
        return msg
    header = raw[2:6]
    if not (type(header[0]) is int and type(header[1]) is int and type(header[2]) is int
            and type(header[3]) is int):
        header = [_check("int", v, n, None) for v, n in zip(header, _HEADER, strict=True)]
    spec = _spec(cls, shapes)
    body = raw[6:]
    if len(body) < len(spec):  # a message without its fields would take defaults: refuse it
        missing = ", ".join(name for name, _, _ in spec[len(body):])
        raise ProtocolError(f"{cls.__name__}: missing field(s) {missing}")
    values = {}
    isfinite = math.isfinite
    for (name, kind, want), v in zip(spec, body, strict=False):  # newer additions ignored
        # What encode writes passes the first test (the checks of _check, in fewer calls);
        # anything else goes through _check, which also says what is wrong.
        if kind == "int":
            ok = type(v) is int
        elif kind == "vec":
            ok = type(v) is list and (want < 0 or len(v) == want) and \
                all(type(a) is float for a in v) and all(map(isfinite, v))
            if ok:
                v = tuple(v)
        elif kind == "float":
            ok = type(v) is float and isfinite(v)
        elif kind == "str":
            ok = type(v) is str and len(v) <= 16384
        else:
            ok = False
        values[name] = v if ok else _check(cls.KINDS[name], v, name, shapes)
    if sender is not None and header[0] != sender:
        raise ProtocolError(f"sender {header[0]} does not match the key's sender {sender}")
    return cls(*header, **values)


def is_stop(payload: bytes) -> bool:
    """The cloud server's stop: a valid Control from it (not anyone's bytes on ``ctl/stop``)."""
    try:
        decode(payload, None, expect=Control, sender=CLOUD)
    except ProtocolError:
        return False
    return True


def encode_round(sender: int, step: int, seq: int, stamp_ns: int, round: int,
                 z: tuple[float, ...]) -> bytes:
    """``encode(Round(sender, step, seq, stamp_ns, round=round, z=z))`` in one packer call,
    byte for byte, for ``z`` a tuple of Python floats (what the consensus rounds hold)."""
    return _packer().pack((Round.TAG, VERSION, sender, step, seq, stamp_ns, round, z))


def message_id(payload: bytes) -> tuple[int, int] | None:
    """``(seq, stamp_ns)`` from a message's header, or None if it has no readable one.

    Reads the msgpack array ``[tag, version, sender, step, seq, stamp_ns, ...]`` with this
    module's limits; it does not validate the rest (:func:`decode` does).
    """
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                              max_bin_len=MAX_PAYLOAD, max_ext_len=0, max_map_len=0,
                              max_str_len=1 << 14, max_array_len=1 << 16)
    except Exception:  # noqa: BLE001 - msgpack raises many types on hostile input
        return None
    if not isinstance(raw, list) or len(raw) < 6:
        return None
    seq, stamp = raw[4], raw[5]
    if type(seq) is not int or type(stamp) is not int:  # bool is not a number here
        return None
    return seq, stamp


def decode_round(payload: bytes, sender: int) -> tuple[int, int, tuple[float, ...]]:
    """(step, round, z) of a Round from ``sender``, as ``decode(payload, expect=Round,
    sender=sender)`` validates it: what :func:`encode_round` writes passes one test here,
    anything else goes through :func:`decode` (which accepts or rejects it)."""
    if len(payload) <= MAX_PAYLOAD:
        try:
            raw = msgpack.unpackb(payload, raw=False, use_list=True, max_bin_len=0, max_ext_len=0,
                                  max_map_len=0, max_str_len=0, max_array_len=1 << 16)
        except Exception:  # noqa: BLE001 - decode says what is wrong
            raw = None
        if type(raw) is list and len(raw) == 8:
            tag, version, who, step, seq, stamp, r, z = raw
            if (type(tag) is int and tag == Round.TAG and type(version) is int and version == VERSION
                    and type(who) is int and who == sender and type(step) is int
                    and type(seq) is int and type(stamp) is int and type(r) is int
                    and type(z) is list and all(type(a) is float for a in z)
                    and all(map(math.isfinite, z))):
                return step, r, tuple(z)
    msg = cast(Round, decode(payload, None, expect=Round, sender=sender))
    return msg.step, msg.round, msg.z


def rows(values: tuple[float, ...], count: int, d: int, name: str) -> np.ndarray:
    """A decoded stack of ``count`` vectors of length d as an array (count, d); ProtocolError if not."""
    if len(values) != count * d:
        raise ProtocolError(f"field {name}: expected {count} x {d} = {count * d} numbers, "
                            f"found {len(values)}")
    return np.array(values, dtype=float).reshape(count, d)



def packed(values: np.ndarray, count: int, d: int, name: str) -> np.ndarray:
    """A decoded "f64" field of ``count`` rows of length d as an array (count, d); ProtocolError
    if its length does not fit."""
    if values.size != count * d:
        raise ProtocolError(f"field {name}: expected {count} x {d} = {count * d} numbers, "
                            f"found {values.size}")
    return values.reshape(count, d)
