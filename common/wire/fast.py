"""Straight-line fast paths of :func:`deepteams.common.wire.decode` and ``encode``, one per
message type (and, for decode, per :class:`~deepteams.common.wire.Shapes`).

wire's general codec loops over a message's fields and branches on each field's kind; a
function written out for one type does the same tests without the loop: a State decodes in
about half the time. The fast decoder accepts only messages that the general one accepts
in one test per field (exactly the type's fields, vectors of exactly their length of finite
Python floats) and returns ``None`` for anything else, which wire then decodes (or rejects) the
general way; so the protocol is the general codec's, whatever the fast path does or does not
take (tests/common/test_wire_fast.py checks both on hostile input). The fast encoder writes the
general encoder's bytes. Functions are generated once per type with ``exec``, as ``dataclasses``
generates ``__init__``: the source is built only from the message classes' own field names.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import fields
from typing import Any

__all__ = ["decoder", "encoder"]

UNROLL = 8  # vectors up to this length are tested element by element, longer ones with all()


def _vector_test(v: str, want: int) -> str:
    if 0 <= want <= UNROLL:
        items = [f"type({v}[{k}]) is float and isfinite({v}[{k}])" for k in range(want)]
        return " and ".join([f"type({v}) is list", f"len({v}) == {want}", *items])
    length = f" and len({v}) == {want}" if want >= 0 else ""
    return (f"type({v}) is list{length} and all(type(a) is float for a in {v}) "
            f"and all(map(isfinite, {v}))")


def decoder(cls: type, spec: tuple[tuple[str, str, int], ...]) -> Callable[[list], Any] | None:
    """``fast(raw) -> cls instance | None`` for an unpacked message ``raw`` of ``cls`` whose
    tag and version were checked; ``spec`` is wire's (name, fast kind, length) per field. None
    if a field needs the general path in every case (kind "slow")."""
    names = [f.name for f in fields(cls)]
    if names[4:] != [name for name, _, _ in spec] or any(k == "slow" for _, k, _ in spec):
        return None
    tests = [f"type(h{k}) is int" for k in range(4)]
    args = [f"h{k}" for k in range(4)]
    for k, (_, kind, want) in enumerate(spec):
        v = f"v{k}"
        if kind == "int":
            tests.append(f"type({v}) is int")
        elif kind == "float":
            tests.append(f"type({v}) is float and isfinite({v})")
        elif kind == "str":
            tests.append(f"type({v}) is str and len({v}) <= 16384")
        else:  # "vec"
            tests.append(_vector_test(v, want))
            v = f"tuple({v})"
        args.append(v)
    unpack = ", ".join(["_tag", "_version", *(f"h{k}" for k in range(4)),
                        *(f"v{k}" for k in range(len(spec)))])
    src = (f"def fast(raw):\n"
           f"    if len(raw) != {6 + len(spec)}:\n"
           f"        return None\n"
           f"    {unpack}, = raw\n"
           f"    if not ({' and '.join(f'({t})' for t in tests)}):\n"
           f"        return None\n"
           f"    return cls({', '.join(args)})\n")
    scope: dict[str, Any] = {"cls": cls, "isfinite": math.isfinite}
    exec(compile(src, f"<wirefast decode {cls.__name__}>", "exec"), scope)  # noqa: S102
    return scope["fast"]


def encoder(cls: type, vec: Callable[[Any], list[float]], tag: int,
            version: int, f64: Callable[[Any], bytes] | None = None) -> Callable[[Any], tuple]:
    """``fields(msg) -> tuple``: what wire.encode packs for a ``cls`` message, in one
    expression (``vec``: wire's vector conversion; ``f64``: its packed arrays')."""
    parts = [str(tag), str(version), "int(m.sender)", "int(m.step)", "int(m.seq)", "int(m.stamp_ns)"]
    for name, kind in cls.KINDS.items():  # type: ignore[attr-defined]
        if kind in ("x", "u", "z", "rows", "floats"):
            parts.append(f"vec(m.{name})")
        elif kind == "f64":
            parts.append(f"f64(m.{name})")
        elif kind == "float":
            parts.append(f"float(m.{name})")
        elif kind == "int":
            parts.append(f"int(m.{name})")
        else:
            parts.append(f"m.{name}")
    src = f"def body(m):\n    return ({', '.join(parts)},)\n"
    scope: dict[str, Any] = {"vec": vec, "f64": f64}
    exec(compile(src, f"<wirefast encode {cls.__name__}>", "exec"), scope)  # noqa: S102
    return scope["body"]
