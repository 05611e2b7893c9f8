"""Journals over Zenoh: a recorder on any host takes what it missed from the processes' journals.

A recording still incomplete at its end takes what it lacks from the run's journals
(deepteams.broker.recording.loop.from_journals). On one machine it reads them from
``RUN_DIR/state``; across hosts the journals are on other disks, so each process serves its
own journal (:func:`serve_journal`) and the recorder asks for what it lacks
(:func:`fetch_journals`), getting per journal a view with the same information as
:func:`~deepteams.common.runtime.journal.read_journal` gives it from a file
(:class:`RemoteJournal`: ``sent()``, ``unconfirmed()``, ``killed_last()``, ``per_key()``).

Key layout (the contract; common/wire/keys.py does not spell these yet)
    ``deepteams/<run>/@journal/<name>`` (:func:`journal_key`): the queryable of one journal,
    ``<name>`` its file's stem (:func:`journal_name`): ``agent-3``, ``agents-0-499``,
    ``server``. The recorder's first query is on ``deepteams/<run>/@journal/*``
    (:func:`journals_selector`). Every reply is on the queryable's own key. ``**`` never matches
    a chunk starting with ``@``, so neither the run's subscriptions (``deepteams/<run>/**``)
    nor the history query (``deepteams/<run>/**/@adv/**``) meet these keys, and the access
    control needs rules of its own (:func:`journal_access_rules`).

Wire (msgpack maps, every one with ``"v": 1``; the query's payload, one map)
    ``{"v": 1, "op": "index"}`` (or a query without payload): one reply,
    ``{"v", "t": "index", "name", "run", "starts", "records", "keys": {key: runs},
    "loose": {key: count}}``: the identities of the journal's publications per key as runs
    (``keys`` is ``None`` when that does not fit in one reply: then fetch with the whole
    ``held``), and how many have no identity (``loose``: not a readable message header).

    ``{"v": 1, "op": "fetch", "held": {key: runs}}``: the journal's publications the querier
    lacks, every SENT record whose message is not in ``held`` (and every one without an
    identity), and every START record, in the journal's order, in parts of about
    :data:`REPLY_BYTES`
    ``{"v", "t": "part", "a": answer, "i": i, "recs": [[kind, seq, key, body], ...]}``, then one
    ``{"v", "t": "end", "a": answer, "parts": n, "records": m, "run", "starts", "unconfirmed":
    [[key, seq]], "killed_last": {key: [seq]}, "per_key": {key: [messages, bytes, last seq]},
    "skipped"}``, the views computed over the whole journal (not only the records sent: which
    puts are unconfirmed depends on the last of each key and on a Report the querier may
    already hold). ``skipped`` counts records larger than :data:`MAX_RECORD`, never sent.
    ``answer`` is a random number of this answer: should two processes serve the same name (a
    process and its restart, briefly), the querier keeps the replies of one answer only.

    A message is identified as the recorder does (deepteams.broker.recording.dedup): by its
    key and its header's ``(seq, stamp_ns)`` (:func:`~deepteams.common.wire.message_id`), not
    by the journal's seq alone: a sender started afresh numbers from 1 again, with new stamps.
    ``runs`` (:func:`held_runs`) is a flat list ``[lo, hi, t_lo, t_hi, ...]``: runs of
    consecutive seqs with non-decreasing stamps, each its first and last seq and stamp; a
    message (seq, stamp) is held when one run has lo <= seq <= hi and t_lo <= stamp <= t_hi.
    One process's messages of one key held whole are one run (four integers) however many
    they are: a 1000-record journal, or a 5000-agent group's 20 batches of ~80 KB each.

    A malformed query (not msgpack, not such a map, too large: :data:`MAX_QUERY`) gets one
    error reply (``reply_err``, UTF-8 text) and nothing else; so does a journal that cannot be
    read. A query while :data:`PENDING` others wait gets an error reply ``busy``.

The two rounds
    :func:`fetch_journals` asks every journal for its index (one small reply each), computes
    what each lacks from ``held`` (conservatively: a journal's run not inside one held run
    is fetched), and then fetches only from the journals that have something the recorder
    lacks, with ``held`` cut to that journal's keys (the journal then decides per message):
    nobody sends a recorder's whole inventory to thousands of processes, and a complete
    journal costs one small reply.

Serving
    The journal is read from disk at each query, so a restarted process serves what its
    killed predecessors wrote (the same file), and a record being appended (a torn tail)
    ends what is served, as for :func:`~deepteams.common.runtime.journal.read_journal`. The
    Zenoh callback only queues the query; one worker thread per served journal reads the
    file and replies, then drops the query (which ends the querier's wait). No query can
    raise out of the worker: anything unexpected becomes an error reply.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import queue
import re
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from deepteams.common.runtime.journal import SENT, START, Journal, JournalView, Record, read_journal
from deepteams.common.wire import message_id
from deepteams.common.wire.messages import MAX_PAYLOAD

__all__ = ["VERSION", "JOURNAL_CHUNK", "REPLY_BYTES", "MAX_RECORD", "MAX_QUERY", "PENDING",
           "journal_key", "journals_selector", "journal_name", "name_of", "held_runs",
           "held_ids", "serve_journal", "JournalService", "fetch_journals", "RemoteJournal",
           "journal_access_rules", "index_query", "fetch_query"]

VERSION = 1
JOURNAL_CHUNK = "@journal"

REPLY_BYTES = 256 * 1024
"""About how many bytes of records one reply carries (a record larger than this goes alone).
Zenoh fragments a message larger than its batch (64 KiB) and accepts up to
``transport/link/rx/max_message_size`` (1 GiB by default): the bound is ours, so a reply of a
5000-agent group's journal (a batch of ~80 KB per step) is a few records, and the router never
holds one huge message per journal."""

MAX_RECORD = MAX_PAYLOAD + 64 * 1024
"""A record's body larger than this is never sent (no message of ours is larger than
:data:`~deepteams.common.wire.messages.MAX_PAYLOAD`): counted as ``skipped``."""

MAX_QUERY = 4 * 1024 * 1024
"""The largest query payload served (a ``held`` of about 100 000 runs: 4 integers each)."""

PENDING = 8
"""Queries waiting for one journal's worker; one more gets the error reply ``busy``."""

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


# ----------------------------------------------------------------------------- the key layout
def journal_key(keys: Any, name: str) -> str:
    """``deepteams/<run>/@journal/<name>``: where journal ``name`` is served (``keys`` a
    :class:`~deepteams.common.wire.Keys`). ValueError for a name that is not one chunk."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"journal name {name!r}: expected letters, digits, '.', '_' or '-'")
    return f"{keys.root}/{JOURNAL_CHUNK}/{name}"


def journals_selector(keys: Any) -> str:
    """``deepteams/<run>/@journal/*``: every journal of the run (the recorder's index query)."""
    return f"{keys.root}/{JOURNAL_CHUNK}/*"


def journal_name(path: str | Path | Journal) -> str:
    """A journal's name on the wire: its file's stem (``state/agents-0-499.jnl`` ->
    ``agents-0-499``)."""
    p = path.path if isinstance(path, Journal) else Path(path)
    return p.stem


def name_of(keys: Any, key: str) -> str | None:
    """The journal name of a reply's key (None for any other key)."""
    prefix = f"{keys.root}/{JOURNAL_CHUNK}/"
    if not key.startswith(prefix):
        return None
    name = key[len(prefix):]
    return name if _NAME.fullmatch(name) else None


# ----------------------------------------------------------------------------- held messages
def held_runs(ids: Iterable[tuple[int, int]]) -> list[int]:
    """``[lo, hi, t_lo, t_hi, ...]``: the (seq, stamp_ns) identities of one key's messages as
    runs of consecutive seqs with non-decreasing stamps (one run per process that sent them,
    usually), each its first and last seq and stamp.

    >>> held_runs([(1, 10), (2, 11), (3, 12), (1, 50), (2, 51), (5, 13)])
    [1, 3, 10, 12, 5, 5, 13, 13, 1, 2, 50, 51]
    """
    out: list[int] = []
    for seq, stamp in sorted(set(ids), key=lambda p: (p[1], p[0])):
        if out and seq == out[-3] + 1 and stamp >= out[-1]:
            out[-3], out[-1] = seq, stamp
        else:
            out += [seq, seq, stamp, stamp]
    return out


def held_ids(ids: Iterable[tuple]) -> dict[str, list[tuple[int, int]]]:
    """key -> the (seq, stamp_ns) held, from identities (key, seq, stamp_ns): those of
    :class:`deepteams.broker.recording.dedup.Seen` (its ``_ids``' keys)."""
    out: dict[str, list[tuple[int, int]]] = {}
    for key, seq, stamp, *_ in ids:
        out.setdefault(key, []).append((int(seq), int(stamp)))
    return out


class _Held:
    """One key's held runs: whether a message (seq, stamp) is among them."""

    def __init__(self, flat: list[int]) -> None:
        self.runs = sorted(tuple(flat[i:i + 4]) for i in range(0, len(flat), 4))
        self.lo = [r[0] for r in self.runs]
        self.top: list[int] = []  # running maximum of hi: where a backward scan may stop
        for r in self.runs:
            self.top.append(r[1] if not self.top else max(self.top[-1], r[1]))

    def holds(self, seq: int, stamp: int) -> bool:
        i = bisect.bisect_right(self.lo, seq) - 1
        while i >= 0 and self.top[i] >= seq:
            lo, hi, t_lo, t_hi = self.runs[i]
            if seq <= hi and t_lo <= stamp <= t_hi:
                return True
            i -= 1
        return False

    def covers(self, run: tuple[int, int, int, int]) -> bool:
        """Whether one run holds the whole of ``run`` (every message of it, whatever its gaps)."""
        lo, hi, t_lo, t_hi = run
        return any(a <= lo and hi <= b and ta <= t_lo and t_hi <= tb for a, b, ta, tb in self.runs)


def _parse_runs(value: Any) -> list[int]:
    if not isinstance(value, list) or len(value) % 4:
        raise ValueError("runs: expected a flat list [lo, hi, t_lo, t_hi, ...]")
    for x in value:
        if type(x) is not int:
            raise ValueError("runs: expected integers")
    for i in range(0, len(value), 4):
        if value[i] > value[i + 1] or value[i + 2] > value[i + 3]:
            raise ValueError(f"run {value[i:i + 4]}: a first after a last")
    return value


def index_query() -> bytes:
    """The payload of an index query."""
    return msgpack.packb({"v": VERSION, "op": "index"})


def fetch_query(held: Mapping[str, Iterable[tuple[int, int]]]) -> bytes:
    """The payload of a fetch query: ``held`` maps a key to the (seq, stamp_ns) held."""
    return msgpack.packb({"v": VERSION, "op": "fetch",
                          "held": {k: held_runs(v) for k, v in held.items()}})


def _parse_query(payload: bytes | None) -> tuple[str, dict[str, _Held]]:
    """(op, held) of a query's payload; ValueError saying what is wrong."""
    if payload is None or not payload:
        return "index", {}
    if len(payload) > MAX_QUERY:
        raise ValueError(f"query of {len(payload)} bytes exceeds {MAX_QUERY}")
    try:
        q = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                            max_bin_len=0, max_ext_len=0, max_str_len=1 << 12,
                            max_array_len=MAX_QUERY, max_map_len=MAX_QUERY)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types on hostile input
        raise ValueError(f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(q, dict) or q.get("v") != VERSION:
        raise ValueError(f"expected a map with \"v\": {VERSION}")
    op = q.get("op", "index")
    if op == "index":
        return op, {}
    if op != "fetch":
        raise ValueError(f"unknown op {op!r}")
    held = q.get("held", {})
    if not isinstance(held, dict):
        raise ValueError("held: expected a map key -> runs")
    return op, {k: _Held(_parse_runs(v)) for k, v in held.items()}


# ----------------------------------------------------------------------------- serving
def _pack(env: dict) -> bytes:
    env["v"] = VERSION
    return msgpack.packb(env, use_bin_type=True)


def _meta(view: JournalView) -> dict[str, Any]:
    return {"run": view.run(), "starts": view.starts(),
            "unconfirmed": sorted([k, s] for k, s in view.unconfirmed()),
            "killed_last": view.killed_last(), "per_key": view.per_key()}


def _index(view: JournalView, name: str) -> bytes:
    ids: dict[str, list[tuple[int, int]]] = {}
    loose: dict[str, int] = {}
    for r in view.sent():
        mid = message_id(r.body)
        if mid is None:
            loose[r.key] = loose.get(r.key, 0) + 1
        else:
            ids.setdefault(r.key, []).append(mid)
    env = {"t": "index", "name": name, "run": view.run(), "starts": view.starts(),
           "records": len(view.records), "keys": {k: held_runs(v) for k, v in ids.items()},
           "loose": loose}
    out = _pack(env)
    if len(out) > REPLY_BYTES:  # too many keys or gaps for one reply: ask with the whole held
        env["keys"] = None
        out = _pack(env)
    return out


def _answer(query: zenoh.Query, key: str, name: str, path: Path, run: str) -> None:
    """Everything a query gets (on the worker thread)."""
    payload = query.payload
    try:
        op, held = _parse_query(None if payload is None else payload.to_bytes())
    except ValueError as exc:
        query.reply_err(f"journal {name}: {exc}")
        return
    if not path.exists():
        query.reply_err(f"journal {name}: no such file")
        return
    view = read_journal(path, run)  # from disk now: a restart's predecessors' records are in it
    if op == "index":
        query.reply(key, _index(view, name))
        return
    answer = int.from_bytes(os.urandom(6), "little")  # tells this answer from another server's
    part: list[list] = []
    size = parts = sent = skipped = 0
    for r in view.records:
        if r.kind == SENT:
            h = held.get(r.key)
            if h is not None:
                mid = message_id(r.body)
                if mid is not None and h.holds(*mid):
                    continue
        elif r.kind != START:
            continue  # facts are the process's own business
        if len(r.body) > MAX_RECORD:
            skipped += 1
            continue
        part.append([r.kind, r.seq, r.key, r.body])
        size += len(r.body) + len(r.key) + 16
        sent += 1
        if size >= REPLY_BYTES:
            query.reply(key, _pack({"t": "part", "a": answer, "i": parts, "recs": part}))
            parts, part, size = parts + 1, [], 0
    if part:
        query.reply(key, _pack({"t": "part", "a": answer, "i": parts, "recs": part}))
        parts += 1
    query.reply(key, _pack({"t": "end", "a": answer, "parts": parts, "records": sent, "skipped": skipped,
                            **_meta(view)}))


@dataclass
class JournalService:
    """One journal's queryable and its worker (:func:`serve_journal`); :meth:`undeclare` ends both."""

    key: str
    name: str
    path: Path
    run: str
    queryable: Any = None
    served: int = 0  # queries answered (an error reply to a malformed one included)
    refused: int = 0  # queries refused busy, or whose answer failed (the querier gone, a bug)
    _queue: queue.Queue = field(default_factory=lambda: queue.Queue(PENDING))
    _worker: threading.Thread | None = None

    def _on_query(self, query: zenoh.Query) -> None:
        """On Zenoh's thread: only hand the query over (or refuse it, busy)."""
        try:
            self._queue.put_nowait(query)
        except queue.Full:
            self.refused += 1
            with contextlib.suppress(Exception):
                query.reply_err(f"journal {self.name}: busy")
            with contextlib.suppress(Exception):
                query.drop()

    def _work(self) -> None:
        while True:
            query = self._queue.get()
            if query is None:
                return
            try:
                _answer(query, self.key, self.name, self.path, self.run)
                self.served += 1
            except zenoh.ZError:  # the querier went away (or its timeout passed)
                self.refused += 1
            except Exception as exc:  # noqa: BLE001 - no query may end the worker
                self.refused += 1
                with contextlib.suppress(Exception):
                    query.reply_err(f"journal {self.name}: {type(exc).__name__}: {exc}")
            finally:
                with contextlib.suppress(Exception):
                    query.drop()  # finalizes the query: the querier's wait ends

    def undeclare(self) -> None:
        """Undeclare the queryable, then end the worker (after the query it is answering)."""
        if self.queryable is not None:
            with contextlib.suppress(zenoh.ZError):
                self.queryable.undeclare()
            self.queryable = None
        while True:  # queries queued and never answered: dropped, so their queriers stop waiting
            try:
                q = self._queue.get_nowait()
            except queue.Empty:
                break
            if q is not None:
                with contextlib.suppress(Exception):
                    q.drop()
        if self._worker is not None:
            with contextlib.suppress(queue.Full):
                self._queue.put(None, timeout=10.0)
            self._worker.join(10.0)
            self._worker = None


def serve_journal(session: zenoh.Session, keys: Any, name: str | None,
                  path_or_journal: str | Path | Journal) -> JournalService:
    """Serve the journal at ``path_or_journal`` (a path or the process's :class:`Journal`) on
    :func:`journal_key` ``(keys, name)`` (``name`` None: the file's stem); the caller
    undeclares the returned service (:meth:`JournalService.undeclare`) before its session
    closes. Another run's journal (or a missing file) is served as empty (or an error reply)."""
    path = path_or_journal.path if isinstance(path_or_journal, Journal) else Path(path_or_journal)
    name = journal_name(path) if name is None else name
    svc = JournalService(journal_key(keys, name), name, path, keys.run)
    svc._worker = threading.Thread(target=svc._work, name=f"journal-{name}", daemon=True)
    svc._worker.start()
    try:
        svc.queryable = session.declare_queryable(svc.key, svc._on_query)
    except BaseException:
        svc.undeclare()
        raise
    return svc


# ----------------------------------------------------------------------------- fetching
class RemoteJournal(JournalView):
    """A journal as a recorder gets it over Zenoh: the records it lacked (and every START),
    with the views computed by the serving process over the whole file.

    ``sent()`` yields only the records fetched; ``unconfirmed()``, ``killed_last()``,
    ``per_key()``, ``starts()`` and ``run()`` are the whole journal's, as
    :func:`~deepteams.common.runtime.journal.read_journal` gives them on the serving host.
    ``complete``: every part and the end arrived (else the records are what did; without the
    end the views are empty, but :meth:`unconfirmed` is the last record of each key fetched).
    ``error``: an error reply's text, if any.
    """

    def __init__(self, name: str, records: list[Record], meta: dict[str, Any] | None, *,
                 complete: bool, error: str | None = None) -> None:
        super().__init__(records)
        self.name = name
        self.meta = meta or {}
        self.complete = complete
        self.error = error

    def __bool__(self) -> bool:
        return self.complete or bool(self.records)

    def run(self) -> str | None:
        got = self.meta.get("run")
        return got if isinstance(got, str) else None

    def starts(self) -> int:
        return int(self.meta.get("starts", 0) or 0)

    def unconfirmed(self) -> set[tuple[str, int]]:
        """As the serving host says; without its end (an answer cut short), the last record
        of each key fetched, to be safe: one of them may be a lost process's put that never
        left it (a later fetch, holding what came, asks again for what is sure)."""
        if "unconfirmed" not in self.meta:
            last: dict[str, int] = {}
            for r in self.sent():
                last[r.key] = r.seq
            return set(last.items())
        return {(str(k), int(s)) for k, s in self.meta.get("unconfirmed", [])}

    def killed_last(self, keep=None) -> dict[str, list[int]]:
        got = self.meta.get("killed_last", {})
        return {k: list(v) for k, v in got.items() if keep is None or keep(k)}

    def per_key(self, keep=None) -> dict[str, list[int]]:
        got = self.meta.get("per_key", {})
        return {k: list(v) for k, v in got.items() if keep is None or keep(k)}


def _unpack(payload: bytes) -> dict | None:
    try:
        env = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                              max_bin_len=MAX_RECORD, max_str_len=1 << 16)
    except Exception:  # noqa: BLE001 - a reply is data from another process: never trusted
        return None
    return env if isinstance(env, dict) and env.get("v") == VERSION else None


def _wanted(index: dict, held: Mapping[str, Iterable[tuple[int, int]]]) -> dict[str, list[int]] | None:
    """The held runs to send the journal of ``index`` (of its keys only), or None if the
    recorder holds all of it (each of the journal's runs within one of its own; a journal
    with messages that have no identity is always fetched, as from_journals takes those)."""
    keys = index.get("keys")
    if keys is None:  # too many keys to list: send the whole held
        return {k: held_runs(v) for k, v in held.items()}
    if not isinstance(keys, dict):
        return {}
    out = {k: held_runs(held.get(k, ())) for k in keys}
    out = {k: v for k, v in out.items() if v}
    if index.get("loose"):
        return out
    for key, flat in keys.items():
        try:
            runs = _parse_runs(flat)
        except ValueError:
            return out
        mine = _Held(out.get(key, []))
        if not all(mine.covers((runs[i], runs[i + 1], runs[i + 2], runs[i + 3]))
                   for i in range(0, len(runs), 4)):
            return out
    return None


def fetch_journals(session: zenoh.Session, keys: Any, held: Mapping[str, Iterable[tuple[int, int]]],
                   timeout: float, *, names: Iterable[str] | None = None,
                   parallel: int = 32) -> dict[str, RemoteJournal]:
    """What every journal served on the run (:func:`serve_journal`) has that ``held`` lacks:
    {journal name: :class:`RemoteJournal`} (records: the START records and the SENT records
    whose message is not in ``held``), within about ``timeout`` seconds in all.

    ``held``: key -> the (seq, stamp_ns) of the messages the recorder holds (:func:`held_ids`).
    ``names``: only these journals (default: every one that answers the index query). A journal with nothing
    missing comes back ``complete`` with no records (its views from the index are partial:
    ``run`` and ``starts`` only). A journal's fetch starts as soon as its index reply is in
    (a hung process delays only its own answer); up to ``parallel`` fetches are out at once.
    """
    deadline = time.monotonic() + timeout
    wanted = None if names is None else set(names)
    out: dict[str, RemoteJournal] = {}
    todo: dict[str, dict[str, list[int]]] = {}
    pending: list[str] = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    parts: dict[str, dict[int, list]] = {}
    ends: dict[str, dict] = {}
    errors: dict[str, str] = {}
    answers: dict[str, Any] = {}
    index_tag = ""  # not a journal name (those are never empty)

    def get(name: str, selector: str, payload: bytes) -> None:
        def on_reply(reply: zenoh.Reply) -> None:
            inbox.put((name, reply))

        def on_end() -> None:
            inbox.put((name, None))

        handler = zenoh.handlers.Callback(on_reply, on_end)
        session.get(selector, handler, payload=payload,
                    timeout=max(deadline - time.monotonic(), 0.05),
                    consolidation=zenoh.ConsolidationMode.NONE)

    get(index_tag, journals_selector(keys), index_query())
    out_now = 1  # queries out (the index's included)
    while out_now:
        while pending and out_now - 1 < parallel:
            name = pending.pop(0)
            try:
                get(name, journal_key(keys, name),
                    msgpack.packb({"v": VERSION, "op": "fetch", "held": todo[name]}))
                out_now += 1
            except zenoh.ZError as exc:
                errors[name] = str(exc)
        left = deadline - time.monotonic() + 1.0  # Zenoh's own timeout ends each query first
        if left <= 0 or not out_now:
            break
        try:
            name, reply = inbox.get(timeout=left)
        except queue.Empty:
            break
        if reply is None:  # that query is over
            out_now -= 1
            continue
        if reply.err is not None:
            if name != index_tag:
                with contextlib.suppress(Exception):
                    errors[name] = reply.err.payload.to_bytes().decode(errors="replace")
            continue
        who = name_of(keys, str(reply.ok.key_expr))
        env = _unpack(reply.ok.payload.to_bytes())
        if env is None or who is None:
            continue
        if name == index_tag:
            if (env.get("t") != "index" or who in out or who in todo
                    or (wanted is not None and who not in wanted)):
                continue
            need = _wanted(env, held)
            if need is None:
                out[who] = RemoteJournal(who, [], {"run": env.get("run"), "starts": env.get("starts")},
                                         complete=True)
            else:
                todo[who] = need
                parts[who] = {}
                pending.append(who)
        elif who != name or answers.setdefault(name, env.get("a")) != env.get("a"):
            continue  # not this journal's, or a second server of the same name (one answer kept)
        elif env.get("t") == "part" and type(env.get("i")) is int and isinstance(env.get("recs"), list):
            parts[name][env["i"]] = env["recs"]
        elif env.get("t") == "end":
            ends[name] = env
    for name in todo:
        end = ends.get(name)
        got = parts[name]
        records: list[Record] = []
        for i in sorted(got):
            for rec in got[i]:
                if (isinstance(rec, list) and len(rec) == 4 and rec[0] in (START, SENT)
                        and type(rec[1]) is int and isinstance(rec[2], str)
                        and isinstance(rec[3], bytes)):
                    records.append(Record(rec[0], rec[1], rec[2], rec[3]))
        complete = (end is not None and type(end.get("parts")) is int
                    and sorted(got) == list(range(end["parts"])) and end.get("records") == len(records))
        if name in pending and name not in errors:
            errors[name] = "not fetched within the timeout"
        out[name] = RemoteJournal(name, records, end, complete=complete, error=errors.get(name))
    return out


# ----------------------------------------------------------------------------- access control
def journal_access_rules(acl: Any, K: Any, senders: Mapping[str, Iterable[str]],
                         recorder: bool) -> None:
    """The access-control rules of the journal queryables (for
    deepteams.common.security.acl, beside ``_cache_rules``): ``senders`` maps a certificate
    common name to the journal names its process serves (``agent-3`` -> ``["agent-3"]``,
    ``group-0-499`` -> ``["agents-0-499"]``); ``acl`` has ``allow(cn, flow, messages,
    key_exprs)`` (acl.py's ``_Acl``; a list of names is one rule for all of them).

    - each sender may declare its own journals' queryables and reply on their keys (one rule
      per sender: it cannot serve, hence forge, another's journal);
    - the senders receive the recorder's queries (one rule for all: a query carries a key and
      the recorder's held ranges, nothing secret; the router routes a query on
      ``@journal/<name>`` only to that name's queryable). The rule must name
      ``@journal/*``: the index query's key is that selector, and a rule on the exact keys
      does not let it through (measured: the egress rule is matched by inclusion);
    - only the recorder may query (``@journal/*`` covers its index query and its fetches),
      and it alone receives the replies. It needs no ``declare_queryable`` egress (measured,
      client mode: the router routes its queries without telling it of the queryables).

    A sender's session inside the router (the cloud server's) is local: it needs no rule.
    """
    every = [journals_selector(K)]
    for cn, names in senders.items():
        acl.allow(cn, "ingress", ["declare_queryable", "reply"], [journal_key(K, n) for n in names])
    if senders:
        acl.allow(list(senders), "egress", ["query"], every)
    if recorder:
        from deepteams.common.security.certs import RECORDER

        acl.allow(RECORDER, "ingress", ["query"], every)
        acl.allow(RECORDER, "egress", ["reply"], every)


LINGER_S = 60.0
"""How long, at most, a process that serves its journal stays after its run for a recorder."""


def linger(session: zenoh.Session, keys: Any, timeout: float = LINGER_S, poll: float = 0.25) -> float:
    """Stay while a recorder is there (its token, ``Keys.recorder_alive``), at most ``timeout``
    seconds; return how long. Across hosts a recorder takes what it missed from the journals at
    its end, after the agents' closing Reports: a process that serves its journal
    (:func:`serve_journal`) keeps serving it until the recorder has finished and gone."""
    gone = threading.Event()
    present = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:  # never blocks: Zenoh's thread
        if sample.kind == zenoh.SampleKind.PUT:
            present.set()
            gone.clear()
        else:
            gone.set()

    t0 = time.monotonic()
    try:  # no recorder now: nothing to wait for (the query ends with the router's last answer)
        if not any(r.ok is not None for r in session.liveliness().get(keys.recorder_alive, timeout=1.0)):
            return time.monotonic() - t0
    except Exception:  # noqa: BLE001 - zenoh raises its own error type: no answer, no recorder
        return time.monotonic() - t0
    sub = session.liveliness().declare_subscriber(keys.recorder_alive, on_token, history=True)
    try:
        # The history's answer comes with the declaration's round trip: a short wait tells
        # (gone meanwhile: no token in it).
        if not present.wait(min(1.0, timeout)):
            return time.monotonic() - t0
        deadline = t0 + timeout
        while not gone.is_set() and time.monotonic() < deadline:
            gone.wait(poll)
    finally:
        sub.undeclare()
    return time.monotonic() - t0
