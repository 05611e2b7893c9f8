"""Message records of the wire protocol: one frozen dataclass per message type.

Every message is a msgpack array ``[tag, version, sender, step, seq, stamp_ns, *fields]``
(:mod:`.codec`): a type tag, the protocol version, the sender id (-1 for the cloud server, -2
for the supervisor), the control step, a per-sender sequence number and the sender's wall-clock
timestamp in ns. New fields go at the end.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from typing import Any, ClassVar

__all__ = ["VERSION", "MAX_PAYLOAD", "CLOUD", "SUPERVISOR", "Shapes", "Message", "Register", "Params",
           "State", "Deep", "Control", "Event", "Round", "Report", "newer_report", "report_counts", "Batch",
           "BatchRegister", "MESSAGE_TYPES"]

VERSION = 2  # 2: one m-row aggregate for every team structure (deepteams.common.structures)
MAX_PAYLOAD = 1 << 20  # bytes; the largest legitimate message is a few KiB
CLOUD = -1
SUPERVISOR = -2
_HEADER = ("sender", "step", "seq", "stamp_ns")


@dataclass(frozen=True)
class Shapes:
    """Vector lengths of this run, for validation: d_x, d_u, the aggregate rows m, consensus d_z.

    0 leaves a length unchecked (a reader without the scenario).
    """

    d_x: int
    d_u: int
    m: int = 0
    d_z: int = 0


# Field kinds: "int", "float", "str", "x" (d_x floats), "u" (d_u floats), "z" (d_z floats),
# "rows" (an m-row aggregate or contribution: m d_x floats, row after row), "floats" (any
# number of floats; the receiver checks the length against its structure), "f64" (a packed
# little-endian float64 array, msgpack bin: a group's K rows; decoded to a read-only numpy
# array, every entry finite; the receiver checks the length against the group's size).
@dataclass(frozen=True)
class Message:
    sender: int
    step: int
    seq: int
    stamp_ns: int
    TAG: ClassVar[int] = 0
    KINDS: ClassVar[dict[str, str]] = {}

    def body(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _HEADER}


@dataclass(frozen=True)
class Register(Message):
    """An agent joins: its own loadings c_i (m,), factors and reference (Section 3C, registration).

    ``alpha`` is its influence factor on the deep state xbar (for readers without the scenario).
    """

    alpha: float = 1.0
    c: tuple[float, ...] = ()
    gamma: float = 1.0
    r: tuple[float, ...] = ()
    pid: int = 0
    epoch: int = 0
    TAG: ClassVar[int] = 1
    KINDS: ClassVar[dict[str, str]] = {"alpha": "float", "c": "floats", "gamma": "float", "r": "x",
                                       "pid": "int", "epoch": "int"}


@dataclass(frozen=True)
class Params(Message):
    """The run's public parameters, computed by the cloud server from all registrations.

    ``public``: the structure's parameter vector (TeamStructure.public); ``epoch``: the phase;
    ``solver``: the method (decomposed, paper) of the global solution the server sends with
    each deep state ("": none, every agent solves the global problem itself).
    """

    n: int = 0
    epoch: int = 0
    public: tuple[float, ...] = ()
    solver: str = ""
    TAG: ClassVar[int] = 2
    KINDS: ClassVar[dict[str, str]] = {"n": "int", "epoch": "int", "public": "floats", "solver": "str"}


@dataclass(frozen=True)
class State(Message):
    """Agent state x_t at step t, its contribution c_i x_t' (m rows), the action u_{t-1} applied,
    its largest slack so far and the CPU time of its last solve."""

    x: tuple[float, ...] = ()
    contrib: tuple[float, ...] = ()
    u_prev: tuple[float, ...] = ()
    slack: float = 0.0
    solve_ns: int = 0
    TAG: ClassVar[int] = 3
    KINDS: ClassVar[dict[str, str]] = {"x": "x", "contrib": "rows", "u_prev": "u", "slack": "float",
                                       "solve_ns": "int"}


@dataclass(frozen=True)
class Deep(Message):
    """The cloud broadcast of step t: the aggregate X_t (m rows), its deep state xbar_t, s_t,
    the number of live agents and ``glob``, the global problem's solution at step t when the
    server solves it (GlobalPolicy.solution; empty: the agents solve it)."""

    xbar: tuple[float, ...] = ()
    X: tuple[float, ...] = ()
    s: tuple[float, ...] = ()
    live: int = 0
    glob: tuple[float, ...] = ()
    TAG: ClassVar[int] = 4
    KINDS: ClassVar[dict[str, str]] = {"xbar": "x", "X": "rows", "s": "x", "live": "int", "glob": "floats"}


@dataclass(frozen=True)
class Control(Message):
    """Run control on ``ctl/stop``: the reason (finished, interrupted, failed: ...)."""

    reason: str = ""
    TAG: ClassVar[int] = 5
    KINDS: ClassVar[dict[str, str]] = {"reason": "str"}


@dataclass(frozen=True)
class Event(Message):
    """Something worth a line in the log: joined, left, straggled, attack, infeasible, ..."""

    kind: str = ""
    agent: int = -1
    text: str = ""
    TAG: ClassVar[int] = 6
    KINDS: ClassVar[dict[str, str]] = {"kind": "str", "agent": "int", "text": "str"}


@dataclass(frozen=True)
class Round(Message):
    """One consensus round of one agent: its current iterate z (step, round)."""

    round: int = 0
    z: tuple[float, ...] = ()
    TAG: ClassVar[int] = 7
    KINDS: ClassVar[dict[str, str]] = {"round": "int", "z": "z"}


@dataclass(frozen=True)
class Report(Message):
    """A process's closing counters: messages and bytes it published, per key."""

    published: int = 0
    bytes: int = 0
    last_seq: int = 0
    per_key: str = "{}"  # JSON object: key -> messages published on it (this report included)
    TAG: ClassVar[int] = 8
    KINDS: ClassVar[dict[str, str]] = {"published": "int", "bytes": "int", "last_seq": "int",
                                       "per_key": "str"}


def report_counts(report: Report) -> dict[str, int] | None:
    """A Report's ``per_key`` as key -> messages, or None if it is not a JSON object of
    non-negative integer counts (the recorder counts it as a bad Report; analyze skips it)."""
    try:
        per_key = json.loads(report.per_key)
    except (ValueError, TypeError, RecursionError):  # "[" * 10000 fits the wire's strings
        return None
    if not isinstance(per_key, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 0
            for k, v in per_key.items()):
        return None
    return per_key


def newer_report(report: Report, latest: dict[int, tuple[int, int]]) -> bool:
    """Whether ``report`` is its sender's newest so far, by (seq, stamp_ns); if so it becomes
    ``latest[sender]``. A restarted process numbers on from its journal, so its Report counts
    what its predecessor published too, with a higher seq: a predecessor's Report that arrives
    after it (from a journal, at the recording's end) must not replace its counts."""
    rid = (report.seq, report.stamp_ns)
    if rid < latest.get(report.sender, rid):
        return False
    latest[report.sender] = rid
    return True


@dataclass(frozen=True)
class Batch(Message):
    """A group's step (``--agents-per-process K``): the states of its agents ``sender`` ..
    ``sender + count - 1`` at step t (count x d_x, row after row), the actions u_{t-1} they
    applied (count x d_u), the group's partial aggregate (the sum of its agents' contributions
    c_i x_i', m rows, summed in agent order), its largest slack so far and the CPU time of
    its last step's solves. One message per group and step instead of K States."""

    count: int = 0
    x: Any = b""
    u_prev: Any = b""
    partial: tuple[float, ...] = ()
    slack: float = 0.0
    solve_ns: int = 0
    TAG: ClassVar[int] = 9
    KINDS: ClassVar[dict[str, str]] = {"count": "int", "x": "f64", "u_prev": "f64", "partial": "rows",
                                       "slack": "float", "solve_ns": "int"}


@dataclass(frozen=True)
class BatchRegister(Message):
    """A group's registration: the Register of each of its agents ``sender`` ..
    ``sender + count - 1``, field by field (alpha, gamma: count; c: count x m; r: count x d_x)."""

    count: int = 0
    alpha: Any = b""
    c: Any = b""
    gamma: Any = b""
    r: Any = b""
    pid: int = 0
    epoch: int = 0
    TAG: ClassVar[int] = 10
    KINDS: ClassVar[dict[str, str]] = {"count": "int", "alpha": "f64", "c": "f64", "gamma": "f64",
                                       "r": "f64", "pid": "int", "epoch": "int"}


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TAG: cls for cls in (Register, Params, State, Deep, Control, Event, Round, Report, Batch,
                             BatchRegister)
}

