"""The wire protocol: message records, their msgpack codec, and the Zenoh key expressions.

This is the only module that imports msgpack or spells a key. Every message is a msgpack array
``[tag, version, sender, step, seq, stamp_ns, *fields]``: a type tag, the protocol version, the
sender id (-1 for the cloud server, -2 for the supervisor), the control step, a per-sender
sequence number and the sender's wall-clock timestamp in ns. New fields go at the end; a
message that lacks any field of its type, an unknown tag or another version is rejected.

Decoding validates everything before anything is used: a size cap before unpacking, the tag and
version, every field's type, vector lengths for this scenario, finite numbers, and that the
sender matches the key the message came on. Failures raise :class:`ProtocolError`.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, cast

import msgpack
import numpy as np

from deepteams.common import wirefast
from deepteams.common.errors import ProtocolError

__all__ = [
    "VERSION", "MAX_PAYLOAD", "CLOUD", "SUPERVISOR", "Shapes", "Message", "Register", "Params",
    "State", "Deep", "Control", "Event", "Round", "Report", "encode", "decode", "Keys",
    "MESSAGE_TYPES", "rows", "encode_round", "decode_round",
]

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
# number of floats; the receiver checks the length against its structure).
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


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TAG: cls for cls in (Register, Params, State, Deep, Control, Event, Round, Report)
}


def _vec(v: Any) -> list[float]:
    if type(v) is tuple and all(type(a) is float for a in v):
        return list(v)  # already flat Python floats (every decoded message)
    return np.asarray(v, dtype=float).reshape(-1).tolist()


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg``: ``[tag, version, sender, step, seq, stamp_ns, *fields]``,
    vectors as lists of floats, "float" fields as floats and "int" fields as ints."""
    cls = type(msg)
    fields_of = _ENCODERS.get(cls)
    if fields_of is None:  # the type's fields in one expression (common/wirefast.py)
        fields_of = _ENCODERS[cls] = wirefast.encoder(cls, _vec, cls.TAG, VERSION)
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
            if kind in ("x", "u", "z", "rows", "floats"):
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
                              max_bin_len=0, max_ext_len=0, max_map_len=0,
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
        fast = _FAST[(cls, shapes)] = wirefast.decoder(cls, _spec(cls, shapes))
    msg = fast(raw) if fast is not None else None
    if msg is not None:  # what encode writes, in one test (common/wirefast.py)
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
                              max_bin_len=0, max_ext_len=0, max_map_len=0,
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


@dataclass(frozen=True)
class Keys:
    """Zenoh key expressions of one run: everything lives under ``deepteams/<run>/``."""

    run: str
    root: str = field(init=False)

    def __post_init__(self) -> None:
        if not self.run or any(c in self.run for c in "/*$#?") or self.run != self.run.strip():
            raise ProtocolError(f"run id {self.run!r} must be a non-empty word without / * $ # ?")
        object.__setattr__(self, "root", f"deepteams/{self.run}")

    @classmethod
    def of_root(cls, root: str) -> Keys:
        """The keys of the run whose root is ``root`` (``deepteams/<run>``)."""
        prefix = "deepteams/"
        if not root.startswith(prefix):
            raise ProtocolError(f"{root!r} is not a run's root (deepteams/<run>)")
        return cls(root[len(prefix):])

    def register(self, i: int) -> str:
        return f"{self.root}/agent/{i}/register"

    def state(self, i: int) -> str:
        return f"{self.root}/agent/{i}/state"

    def round(self, i: int) -> str:
        return f"{self.root}/agent/{i}/round"

    def report(self, i: int) -> str:
        return f"{self.root}/cloud/report" if i == CLOUD else f"{self.root}/agent/{i}/report"

    def event(self, sender: int) -> str:
        return f"{self.root}/event/{_who(sender)}"

    @property
    def params(self) -> str:
        return f"{self.root}/cloud/params"

    @property
    def deep(self) -> str:
        return f"{self.root}/cloud/deep"

    def ctl(self, command: str) -> str:
        return f"{self.root}/ctl/{command}"

    def alive(self, i: int | str) -> str:
        return f"{self.root}/alive/{i}"

    @property
    def all(self) -> str:
        return f"{self.root}/**"

    @property
    def all_registers(self) -> str:
        return f"{self.root}/agent/*/register"

    @property
    def all_states(self) -> str:
        return f"{self.root}/agent/*/state"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    @property
    def all_reports(self) -> str:
        return f"{self.root}/agent/*/report"

    # -- key expressions of whole subtrees (subscriptions and the access control's rules)
    def agent_tree(self, i: int | str | None = None) -> str:
        """Everything agent i publishes (``None``: every agent's)."""
        return f"{self.root}/agent/**" if i is None else f"{self.root}/agent/{i}/**"

    def agent_prefix(self, i: int) -> str:
        """The prefix of agent i's keys."""
        return f"{self.root}/agent/{i}/"

    def tree(self, part: str) -> str:
        """``cloud``, ``ctl``, ``event`` or ``alive``: the subtree under ``<root>/<part>``."""
        if part not in ("cloud", "ctl", "event", "alive"):
            raise ValueError(f"no subtree {part!r} in a run's keys")
        return f"{self.root}/{part}/**"

    @property
    def server_trees(self) -> list[str]:
        """What the cloud server publishes on: its own keys, the controls and the events."""
        return [self.tree("cloud"), self.tree("ctl"), self.tree("event")]

    # -- caches of late joiners (Zenoh's advanced pub/sub: queryables under ``@adv``)
    @property
    def history(self) -> str:
        """The recorder's history query: every cache of the run."""
        return f"{self.root}/**/@adv/**"

    @staticmethod
    def adv(key: str) -> str:
        """The cache queryables of the publishers on ``key`` (a key or a subtree)."""
        return f"{key}/@adv/**"

    @staticmethod
    def restored(key: str) -> str:
        """The queryable of a restarted process's journaled samples of ``key``."""
        return f"{key}/@adv/restored"

    def process_cache(self, zid: str) -> str:
        """A group process's one cache queryable, where :attr:`history` meets it."""
        return f"{self.root}/@adv/process/{zid}"

    def sender_of(self, key: str) -> int:
        """The sender id a key belongs to; ProtocolError for keys outside this run."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            raise ProtocolError(f"key {key!r} is not under {self.root}")
        parts = key[len(prefix):].split("/")
        if parts[0] in ("agent", "alive") and len(parts) >= 2:
            try:
                return int(parts[1])
            except ValueError as exc:
                raise ProtocolError(f"key {key!r}: agent id {parts[1]!r} is not an integer") from exc
        if parts[0] == "cloud":
            return CLOUD
        if parts[0] == "ctl":
            return SUPERVISOR
        if parts[0] == "event" and len(parts) == 2:
            if parts[1].isdigit():
                return int(parts[1])
            named = {"cloud": CLOUD, "supervisor": SUPERVISOR}
            if parts[1] in named:
                return named[parts[1]]
        raise ProtocolError(f"key {key!r} is not a deepteams key")


def _who(sender: int) -> str:
    return {CLOUD: "cloud", SUPERVISOR: "supervisor"}.get(sender, str(sender))
