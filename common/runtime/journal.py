"""One journal per process: everything it sent and the few facts it needs to resume.

Every process of a run that writes anything for a restart (an agent, a group of agents, a
consensus peer, the cloud server, the recorder, the supervisor) appends to one file,
``RUN_DIR/state/<process>.jnl`` (:mod:`deepteams.common.runtime.rundir`), in one format:

    [u32 size][u8 kind][u32 seq][u16 key length][key (UTF-8)][body]

``size`` counts the bytes after itself. ``kind`` is :data:`START` (a process started: body
``{"run", "pid"}`` as JSON, written with the first record), :data:`SENT` (a payload the process
published on ``key``, ``seq`` its sequence number) or :data:`FACT` (something it learnt or
decided, named by ``key``: the aggregate an agent acted on, learned public parameters, the
result, the supervisor's fault log; the last record of a key is its value). Facts are held
in memory until the next publication or :meth:`Journal.flush`, so the hot path costs one
``write`` per step: an agent's step is one record of the aggregate it acted on and one of
the state it publishes, in one syscall, before the state leaves the process.

Everything else is a view of the records (:class:`JournalView`): the counts per key and the
last sequence numbers a restart continues (and those of each killed predecessor), an agent's
checkpoint, a consensus peer's rounds of the previous step, the last samples a restart
serves to a late recorder, the messages a recorder missed. A record cut short by a kill
ends the readable part: what came before stands.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "agent-0.jnl"
>>> j = Journal(p, "r1")
>>> j.fact("X/0", b"x0")
>>> j.sent("k/a", 1, b"a1"); j.sent("k/a", 2, b"a2"); j.sent("k/b", 1, b"b1")
>>> j.close()
>>> with open(p, "ab") as f:
...     _ = f.write(b"\\x30\\x00")  # a record cut short
>>> v = read_journal(p, "r1")
>>> v.per_key()["k/a"], v.fact("X/0"), [list(q) for q in v.last_sent(1).values()]
([2, 4, 2], b'x0', [[b'a2'], [b'b1']])
>>> j = Journal(p, "r1", fresh=False); j.sent("k/a", 3, b"a3"); j.close()
>>> read_journal(p, "r1").killed_last()
{'k/a': [2], 'k/b': [1]}
>>> read_journal(p, "another run").records
[]
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Journal", "JournalView", "Record", "read_journal", "START", "SENT", "FACT"]

START, SENT, FACT = 1, 2, 3
_HEAD = struct.Struct("<IBIH")  # size (after these 4 bytes), kind, seq, key length
_BODY = _HEAD.size - 4


class Journal:
    """Appends records to one process's journal; ``fresh``: a first start (an earlier file goes).

    Writing never raises: a journal that cannot be written (a full disk, the folder gone) stops,
    :attr:`failed` says why, and the process goes on (its restart then resumes from less)."""

    def __init__(self, path: Path, run: str, *, fresh: bool = True) -> None:
        self.path = Path(path)
        self.failed: str | None = None
        self._fd: int | None = None
        self._keys: dict[str, bytes] = {}
        start = json.dumps({"run": run, "pid": os.getpid()}).encode()
        self._pending = bytearray(_record(START, 0, b"", start))
        with contextlib.suppress(OSError):
            if fresh:
                self.path.unlink(missing_ok=True)
            else:  # a torn last record would hide everything appended after it: cut it off
                raw = self.path.read_bytes()
                if read_journal(self.path).run() not in (None, run):
                    self.path.unlink()  # another run's: this run starts it anew
                else:
                    end = _readable(raw)
                    if end < len(raw):
                        os.truncate(self.path, end)

    def _key(self, key: str) -> bytes:
        k = self._keys.get(key)
        if k is None:
            k = self._keys[key] = key.encode()
        return k

    def fact(self, key: str, body: bytes) -> None:
        """A fact, written with the next publication (or :meth:`flush`)."""
        self._pending += _record(FACT, 0, self._key(key), body)

    def sent(self, key: str, seq: int, payload: bytes) -> None:
        """A publication (and the facts held so far), in one write: call it before the put."""
        self._pending += _record(SENT, seq, self._key(key), payload)
        self.flush()

    def flush(self) -> None:
        if not self._pending or self.failed is not None:
            return
        try:
            if self._fd is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            os.write(self._fd, self._pending)
        except OSError as exc:  # no single write may kill the process: the journal is what is lost
            self.failed = f"{self.path}: {exc}"
            self.close()
        self._pending.clear()

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None


def _record(kind: int, seq: int, key: bytes, body: bytes) -> bytes:
    return _HEAD.pack(_BODY + len(key) + len(body), kind, seq & 0xFFFFFFFF, len(key)) + key + body


@dataclass(frozen=True)
class Record:
    kind: int
    seq: int
    key: str
    body: bytes


def _scan(raw: bytes) -> Iterator[tuple[int, Record]]:
    """(end offset, record) of each readable record."""
    at, end = 0, len(raw)
    while at + _HEAD.size <= end:
        size, kind, seq, klen = _HEAD.unpack_from(raw, at)
        stop = at + 4 + size
        if size < _BODY + klen or stop > end or kind not in (START, SENT, FACT):
            return  # cut by a kill (or not this format): what came before stands
        body = at + _HEAD.size
        try:
            key = raw[body:body + klen].decode()
        except UnicodeDecodeError:
            return
        yield stop, Record(kind, seq, key, bytes(raw[body + klen:stop]))
        at = stop


def _records(raw: bytes) -> Iterator[Record]:
    return (r for _, r in _scan(raw))


def _readable(raw: bytes) -> int:
    end = 0
    for stop, _ in _scan(raw):
        end = stop
    return end


def read_journal(path: Path, run: str | None = None) -> JournalView:
    """The readable records of ``path`` (none if it is absent, unreadable or, with ``run``,
    another run's)."""
    try:
        raw = Path(path).read_bytes()
    except OSError:
        return JournalView([])
    records = list(_records(raw))
    if run is not None and records:
        try:
            first = json.loads(records[0].body) if records[0].kind == START else {}
        except ValueError:
            first = {}
        if not isinstance(first, dict) or first.get("run") != run:
            return JournalView([])
    return JournalView(records)


class JournalView:
    """What a journal says: every view a restart, a recorder or a summary needs."""

    def __init__(self, records: list[Record]) -> None:
        self.records = records

    def __bool__(self) -> bool:
        return bool(self.records)

    def run(self) -> str | None:
        """The run id the journal's first process wrote (None if it has no start record)."""
        if not self.records or self.records[0].kind != START:
            return None
        try:
            got = json.loads(self.records[0].body).get("run")
        except (ValueError, AttributeError):
            return None
        return got if isinstance(got, str) else None

    def starts(self) -> int:
        """How many processes wrote this journal (1 + restarts)."""
        return sum(1 for r in self.records if r.kind == START)

    def sent(self, key: str | None = None) -> Iterator[Record]:
        """The publications, in order (only ``key``'s if given)."""
        return (r for r in self.records if r.kind == SENT and (key is None or r.key == key))

    def per_key(self, keep=None) -> dict[str, list[int]]:
        """key -> [messages, bytes, last seq] over every process of this journal (``keep``: a
        predicate on keys, e.g. one agent's of a group's journal)."""
        out: dict[str, list[int]] = {}
        for r in self.sent():
            if keep is not None and not keep(r.key):
                continue
            e = out.get(r.key)
            if e is None:
                e = out[r.key] = [0, 0, -1]
            e[0] += 1
            e[1] += len(r.body)
            e[2] = r.seq
        return out

    def killed_last(self, keep=None) -> dict[str, list[int]]:
        """key -> the last sequence number of each process that was followed by a restart (a
        message still in Zenoh's queue when a kill came never left: see broker/analysis)."""
        out: dict[str, list[int]] = {}
        last: dict[str, int] = {}
        seen_start = False
        for r in self.records:
            if r.kind == START:
                if seen_start:
                    for key, seq in last.items():
                        out.setdefault(key, []).append(seq)
                seen_start = True
            elif r.kind == SENT and (keep is None or keep(r.key)):
                last[r.key] = r.seq
        return out

    def unconfirmed(self) -> set[tuple[str, int]]:
        """(key, seq) of the last publication per key of this journal's last process if it ended
        without a Report (killed, never restarted: an agent lost for good). Journaled before its
        put, it may never have left the process, so a recording does not take it from here."""
        last: dict[str, int] = {}
        reported = False
        for r in self.records:
            if r.kind == START:
                last, reported = {}, False
            elif r.kind == SENT:
                last[r.key] = r.seq
                reported = reported or r.key.endswith("/report")
        return set() if reported else set(last.items())

    def last_sent(self, keep: int) -> dict[str, deque[bytes]]:
        """The last ``keep`` payloads per key."""
        out: dict[str, deque[bytes]] = {}
        for r in self.sent():
            q = out.get(r.key)
            if q is None:
                q = out[r.key] = deque(maxlen=max(keep, 0))
            q.append(r.body)
        return {k: v for k, v in out.items() if v}

    def facts(self, key: str) -> list[bytes]:
        return [r.body for r in self.records if r.kind == FACT and r.key == key]

    def fact(self, key: str) -> bytes | None:
        """The last value of fact ``key`` (None if never written)."""
        for r in reversed(self.records):
            if r.kind == FACT and r.key == key:
                return r.body
        return None

    def fact_json(self, key: str, default=None):
        body = self.fact(key)
        if body is None:
            return default
        try:
            return json.loads(body)
        except ValueError:
            return default
