"""A group's Batch read as its agents' States: one validated view of its rows, vectorized.

A group ``a-b`` (``--agents-per-process``) publishes one :class:`~deepteams.common.wire.Batch`
per step on ``group/<a>-<b>/batch`` instead of b - a + 1 States: the states (count x d_x) and
the actions u_{t-1} (count x d_u) of agents a..b, and its partial aggregate (the sum of their
contributions c_i x_i', m x d_x). Every reader (the recorder's derived channels, ``analyze``,
``deepteams.read_run``) takes a batch apart with :func:`batch_rows`, which checks it against
the key it came on: a batch of another group, of the wrong size or with rows of the wrong length
is a ProtocolError (the recorder keeps its bytes on the raw channel and counts it malformed).
The wire decoder already refused non-finite entries and a sender other than the key's (a).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.errors import ProtocolError
from deepteams.common.wire import Batch, BatchRegister, Keys, Message, State

__all__ = ["BatchRows", "batch_rows", "register_rows", "rows_of"]


@dataclass(frozen=True)
class BatchRows:
    """A batch's rows: agents ``first`` .. ``first + count - 1`` at ``step``; ``x`` (count, d_x),
    ``u_prev`` (count, d_u), ``partial`` (m * d_x,) (read-only arrays, no copies)."""

    step: int
    first: int
    x: np.ndarray
    u_prev: np.ndarray
    partial: np.ndarray

    @property
    def count(self) -> int:
        return self.x.shape[0]

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.first, self.first + self.count)


def _group(keys: Keys, key: str, msg: Message) -> tuple[int, int]:
    group = keys.group_of(key)
    if group is None:
        raise ProtocolError(f"a {type(msg).__name__} on {key!r}, which is not a group's key")
    a, b = group
    count = getattr(msg, "count", None)
    if msg.sender != a:
        raise ProtocolError(f"{key}: sender {msg.sender}, the group's first agent is {a}")
    if type(count) is not int or count != b - a + 1:
        raise ProtocolError(f"{key}: count {count!r}, group {a}-{b} has {b - a + 1} agents")
    return a, count


def _width(values: np.ndarray, count: int, d: int | None, name: str, key: str) -> np.ndarray:
    """``values`` as (count, d); d None: whatever whole rows it holds (a reader without scenario)."""
    size = values.size
    if d is None:
        if size % count:
            raise ProtocolError(f"{key}: field {name} holds {size} numbers, not {count} rows")
        d = size // count
    if size != count * d:
        raise ProtocolError(f"{key}: field {name} holds {size} numbers, expected {count} x {d}")
    return values.reshape(count, d)


def batch_rows(keys: Keys, key: str, msg: Batch, d_x: int | None = None, d_u: int | None = None,
               m: int | None = None) -> BatchRows:
    """The rows of a Batch received on ``key``; ProtocolError if it does not fit its group or
    the run's sizes (None: not checked beyond whole rows)."""
    first, count = _group(keys, key, msg)
    x = _width(np.asarray(msg.x, dtype=float), count, d_x, "x", key)
    u = _width(np.asarray(msg.u_prev, dtype=float), count, d_u, "u_prev", key)
    partial = np.asarray(msg.partial, dtype=float)
    if m is not None and partial.size != m * x.shape[1]:
        raise ProtocolError(f"{key}: partial holds {partial.size} numbers, expected {m} x {x.shape[1]}")
    return BatchRows(msg.step, first, x, u, partial)


def register_rows(keys: Keys, key: str, msg: BatchRegister,
                  m: int | None = None, d_x: int | None = None) -> dict[str, np.ndarray]:
    """A BatchRegister's fields per agent: alpha, gamma (count,), c (count, m), r (count, d_x)."""
    _, count = _group(keys, key, msg)
    return {"alpha": _width(np.asarray(msg.alpha, dtype=float), count, 1, "alpha", key)[:, 0],
            "gamma": _width(np.asarray(msg.gamma, dtype=float), count, 1, "gamma", key)[:, 0],
            "c": _width(np.asarray(msg.c, dtype=float), count, m, "c", key),
            "r": _width(np.asarray(msg.r, dtype=float), count, d_x, "r", key)}


def rows_of(keys: Keys, key: str, msg: Message, d_x: int | None = None,
            d_u: int | None = None) -> BatchRows | None:
    """A State or a Batch as rows (a State: one row, its contribution as the partial); None for
    any other message. ProtocolError for a batch that does not fit (:func:`batch_rows`)."""
    if isinstance(msg, Batch):
        return batch_rows(keys, key, msg, d_x, d_u)
    if isinstance(msg, State):
        return BatchRows(msg.step, msg.sender, np.asarray(msg.x, dtype=float)[None, :],
                         np.asarray(msg.u_prev, dtype=float)[None, :],
                         np.asarray(msg.contrib, dtype=float))
    return None
