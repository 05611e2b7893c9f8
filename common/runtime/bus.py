"""Zenoh sessions for deepteams processes: configuration and a counting publisher.

Multicast scouting is off and endpoints are explicit (loopback by default). Open a session only
after ``fork()`` and always as a context manager: a session opened before a fork makes
``close()`` hang in the child, and a process that exits with an open session can hang.
Subscriber callbacks run on Zenoh's threads: they only hand bytes to a queue.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import socket
import sys
import threading
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext

from deepteams.common.runtime.cache import CACHED, ProcessCache, SessionPut
from deepteams.common.runtime.journal import Journal, JournalView
from deepteams.common.runtime.restored import RestoredCache
from deepteams.common.wire import Message, Report, encode

__all__ = ["DEFAULT_ENDPOINT", "CONNECT_TIMEOUT_MS", "make_config", "free_endpoint", "free_endpoints",
           "Outbox", "Inbox", "send_report", "PUBLISHER_CACHE", "CACHE_ENV", "publisher_cache",
           "CachingPublisher", "open_session", "LEASE_MS", "KEEP_ALIVES", "LEASE_ENV",
           "lease_ms", "LEAN_RUNTIME", "use_lean_runtime", "ROUTER_RX_THREADS", "ROUTER_RX_ENV",
           "router_runtime", "ZENOH_CONFIG_ENV", "OWNED_KEYS", "user_config", "apply_user_config"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


CONNECT_TIMEOUT_MS = 60_000
"""How long a client keeps retrying its router before ``zenoh.open`` fails (``connect/timeout_ms``)."""

MAX_SESSIONS = 10_000
"""Sessions a router or peer accepts (zenoh's default is 1000: n = 1000 agents plus a recorder)."""

ACCEPT_PENDING = 1_000
"""Handshakes a router or peer runs at once (zenoh's default is 100)."""

LEASE_MS = 10_000
"""Zenoh's session lease (``transport/link/tx/lease``, zenoh's default kept): a peer that sends
nothing for this long (a SIGSTOPped agent: its keep-alive task stops with it) is closed, its
liveliness tokens vanish, and the server sees it gone. Both ends announce their lease at the
handshake and each expires the other by the announced one, so every process sets it.

2 s would see a hung agent within ~1.5 s (measured), and is safe at n = 300 processes on 2
cores (20 steps: no liveliness loss), but not at n = 1000: while the router takes 1000
sessions' first states it reads keep-alives late, and 2 s lost 992 live agents at step 0,
5 s lost 429 (``deepteams run --n 1000 --steps 5``, shared 2-core machine); 10 s lost none.
``DEEPTEAMS_ZENOH_LEASE_MS`` (:data:`LEASE_ENV`) sets it for smaller runs or faster machines."""

KEEP_ALIVES = 4
"""Keep-alive messages per lease on an idle link (``transport/link/tx/keep_alive``, zenoh's
default: one every ``lease / 4``); a lease expires only after this many in a row are late. They
are sent by Zenoh's own threads, not Python's, so a busy interpreter does not delay them; a
saturated router reading them late does (see :data:`LEASE_MS`)."""


PUBLISHER_CACHE = 64
"""Samples each :class:`Outbox` publisher keeps per key for a restarted recorder (0: none).

A killed recorder loses what it had not flushed (at most ~0.2 s of traffic, see
broker/recording/loop.py) and everything published until its successor has subscribed (the
supervisor notices the exit, recovers the file and forks a new recorder: about 1.2 s measured
on the 100-agent nemesis run, 2 cores). Each key carries at most one message per step (State,
Deep, Register, Report; consensus Rounds a few per step), and a run steps at most ~10 times a
second at n = 100 (slower at n = 1000), so that gap is ~15 samples per key; 64 keeps four
times that, at ~64 x 200 B per key of memory. The new recorder's subscription asks every
publisher for its cache (Zenoh's advanced pub/sub: a queryable under ``<key>/@adv/pub/...``)
and drops what it already has (broker/recording: duplicates by key, seq and stamp). A group of
agents in one process keeps them in one :class:`~deepteams.common.runtime.cache.ProcessCache` instead.
"""

CACHE_ENV = "DEEPTEAMS_PUBLISHER_CACHE"
"""Environment variable overriding :data:`PUBLISHER_CACHE` (``0`` turns the caches off), read
when an :class:`Outbox` is made; forked processes inherit it. For fault studies and tests."""


def publisher_cache() -> int:
    """:data:`PUBLISHER_CACHE`, or the ``DEEPTEAMS_PUBLISHER_CACHE`` environment override."""
    value = os.environ.get(CACHE_ENV, "").strip()
    if not value:
        return PUBLISHER_CACHE
    try:
        samples = int(value)
    except ValueError:
        return PUBLISHER_CACHE
    return max(samples, 0)


LEASE_ENV = "DEEPTEAMS_ZENOH_LEASE_MS"
"""Environment variable overriding :data:`LEASE_MS` (milliseconds, >= 500), for studies of the
trade-off between detecting hung processes fast and losing busy ones."""


def lease_ms() -> int:
    """:data:`LEASE_MS`, or the ``DEEPTEAMS_ZENOH_LEASE_MS`` environment override."""
    try:
        return max(int(os.environ.get(LEASE_ENV, "") or LEASE_MS), 500)
    except ValueError:
        return LEASE_MS


LEAN_RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app), app: (worker_threads: 1))"
"""Zenoh's runtimes for a process that sends and receives a few small messages per step (an
agent, a consensus peer): receiving, accepting and network tasks handed over to one
application worker thread, instead of zenoh's default of about 10 threads (on 2 cores), each
step waking several of them. Measured, one client against a router, 2000 steps: the process's
CPU per step 150 -> 115 us, its Zenoh threads' 70 -> 48 us; consensus n = 100 ring, K = 20:
52-57 -> 62-70 rounds/s (benchmarks/bench_consensus.py, alternated)."""


def use_lean_runtime() -> None:
    """:data:`LEAN_RUNTIME` as ``ZENOH_RUNTIME`` unless that is set: call it after ``fork()``
    and before the process's first session (zenoh reads it when its runtime starts)."""
    os.environ.setdefault("ZENOH_RUNTIME", LEAN_RUNTIME)


ROUTER_RX_THREADS = 32
"""Worker threads of a router's receiving runtime (``ZENOH_RUNTIME``'s ``rx``; zenoh's default
is a few). Zenoh (1.10) sets ``SO_LINGER`` to 10 s on its TCP and TLS sockets and closes a
link from the receiving task that found its lease expired: when the peer is unreachable (a
host cut off for longer than the lease) and something is still unsent, ``close()`` blocks that
worker thread for up to 10 s. With zenoh's few rx workers, the sessions of a cut-off host
expiring together blocked all of them, and the router read nobody else's messages until the
link came back: with host B (10 agents) cut off for 6 s and a 2 s lease, host A's 10 agents
straggled for 4 steps as well (every run, ``gdb``: every rx worker in ``close``); with 24 or
32 rx workers, none did (B's 10 sessions closed at once, 10 workers waiting in the kernel's
linger, the others reading; tests/security/test_three_hosts_partition.py). So a router has
this many, enough for a cut-off host of up to about this many agent processes (idle workers
only park; their cost at n = 300 and more is not measured yet on a quiet machine), when
:func:`open_session` opens it as its process's first session.
``DEEPTEAMS_ZENOH_ROUTER_RX`` (:data:`ROUTER_RX_ENV`) sets it (0: zenoh's default); a
``ZENOH_RUNTIME`` already set is kept as it is, but for the agents' :data:`LEAN_RUNTIME`."""

ROUTER_RX_ENV = "DEEPTEAMS_ZENOH_ROUTER_RX"


def router_runtime() -> str | None:
    """The ``ZENOH_RUNTIME`` a router process gets (None: zenoh's default)."""
    try:
        threads = int(os.environ.get(ROUTER_RX_ENV, "") or ROUTER_RX_THREADS)
    except ValueError:
        threads = ROUTER_RX_THREADS
    return f"(rx: (worker_threads: {threads}))" if threads > 0 else None


ZENOH_CONFIG_ENV = "DEEPTEAMS_ZENOH_CONFIG"
"""Environment variable naming the user's Zenoh configuration (``--zenoh-config FILE.json5``):
read by :func:`make_config` in every process (forked processes inherit it)."""

OWNED_KEYS = ("mode", "access_control")
"""Keys of a Zenoh configuration that deepteams owns: each process's role, and the run's access
control (with ``--certs``). A user configuration that sets one is refused, naming it."""


def user_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The user's Zenoh configuration (JSON5, as zenohd reads it), checked: ConfigError naming
    ``--zenoh-config`` for a file that cannot be read, that Zenoh refuses, or that sets a key we
    own (:data:`OWNED_KEYS`)."""
    import json5

    from deepteams.common.errors import ConfigError

    try:
        text = Path(path).read_text()
        tree = json5.loads(text)
    except (OSError, ValueError) as exc:
        raise ConfigError("--zenoh-config", f"{path}: {exc}") from None
    if not isinstance(tree, dict):
        raise ConfigError("--zenoh-config", f"{path}: expected an object of Zenoh settings")
    for key in OWNED_KEYS:
        if key in tree:
            raise ConfigError("--zenoh-config", f"{path}: {key!r} is deepteams' own (each process's role "
                                                "and the run's access control); remove it")
    try:
        zenoh.Config.from_json5(text)
    except (zenoh.ZError, ValueError) as exc:
        raise ConfigError("--zenoh-config", f"{path}: Zenoh refuses it: {exc}") from None
    return tree


def _leaves(tree: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in tree.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict) and value:
            yield from _leaves(value, path)
        else:
            yield path, value


def apply_user_config(conf: zenoh.Config, tree: dict[str, Any]) -> None:
    """The user's settings over ours, leaf by leaf (ours stay where the user sets nothing)."""
    for path, value in _leaves(tree):
        conf.insert_json5(path, json.dumps(value))


def make_config(mode: str, *, listen: list[str] | None = None,
                connect: list[str] | None = None,
                connect_timeout_ms: int = CONNECT_TIMEOUT_MS) -> zenoh.Config:
    """A Zenoh config: ``mode`` is router, peer or client; no multicast scouting.

    Shared memory is off in every mode. Zenoh (1.10) gives each SHM-capable transport one
    counter per priority (8) from a fixed table of 2810 in the accepting process's SHM
    segment, and a router whose table is full answers the 352nd client's OpenSyn with a close
    (``No available SHM counters`` in its debug log) instead of falling back to TCP: that was
    the ceiling of about 354 agents per router. Our messages are far below zenoh's SHM
    threshold (3 KiB), so nothing used SHM anyway; without it each session also costs one
    file descriptor, mapping and /dev/shm entry less in the router.

    A client retries its connect endpoints (50 ms, doubling, at most 1 s apart) for
    ``connect_timeout_ms`` (``-1``: forever; ``0``: one try, zenoh's client default) before
    ``zenoh.open`` raises, so agents may start before the router listens or while it is busy
    accepting hundreds of others.

    The session lease is :func:`lease_ms` (:data:`LEASE_MS`, 10 s, unless overridden) with
    :data:`KEEP_ALIVES` keep-alives per lease. A router opened with :func:`open_session` as
    its process's first session gets :data:`ROUTER_RX_THREADS` receiving threads.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen or []))
    conf.insert_json5("connect/endpoints", json.dumps(connect or []))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", json.dumps(lease_ms()))
    conf.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVES))
    if mode == "client":
        conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
        conf.insert_json5("connect/exit_on_failure", "true")
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}))
    else:
        conf.insert_json5("transport/unicast/max_sessions", json.dumps(MAX_SESSIONS))
        conf.insert_json5("transport/unicast/accept_pending", json.dumps(ACCEPT_PENDING))
        # Do not wait for the router at startup; connect attempts keep going in the background.
        conf.insert_json5("connect/timeout_ms", "-1" if connect else "0")
    user = os.environ.get(ZENOH_CONFIG_ENV, "").strip()
    if user:  # --zenoh-config: the user's settings over ours (checked when the command started)
        apply_user_config(conf, user_config(user))
    return conf


@contextlib.contextmanager
def open_session(conf: zenoh.Config, what: str) -> Iterator[zenoh.Session]:
    """``with zenoh.open(conf)``, except that a close that times out is reported, not raised.

    Zenoh gives a session's close 10 s; a router with thousands of declarations (n = 4000
    grouped agents) can take longer, and the ``ZError`` it then raises from the ``with`` would
    lose what the process still has to write (its result, its summary) after the session ends.
    Everything has been sent by then; the close's timeout only ends the wait for the teardown.
    """
    session = _open(conf)
    try:
        yield session
    finally:
        failed: list[BaseException] = []

        def close() -> None:
            try:
                session.close()
            except zenoh.ZError as exc:
                failed.append(exc)

        # The close in a thread, waited for CLOSE_WAIT_S at most: a router with 10^4 grouped
        # agents' declarations was seen taking minutes to close (the process exits anyway).
        closer = threading.Thread(target=close, name="zenoh-close", daemon=True)
        closer.start()
        closer.join(CLOSE_WAIT_S)
        if closer.is_alive():
            print(f"deepteams: {what}: the Zenoh session did not close within {CLOSE_WAIT_S:g} s; "
                  "going on without waiting", file=sys.stderr)
        for exc in failed:
            print(f"deepteams: {what}: closing the Zenoh session: {exc}", file=sys.stderr)


def _open(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open``; a router with :func:`router_runtime` as ``ZENOH_RUNTIME`` (read when the
    process's first session starts zenoh's runtime), set for the open only: processes forked or
    started later (agents: :func:`use_lean_runtime`) do not inherit it."""
    runtime = router_runtime() if json.loads(conf.get_json("mode")) == "router" else None
    before = os.environ.get("ZENOH_RUNTIME")
    # Ours to replace: none, or the agents' lean one (use_lean_runtime in this process, or
    # inherited from one that ran agents): one worker would stall a router on the first close.
    ours = runtime is not None and before in (None, LEAN_RUNTIME)
    if runtime is not None and ours:
        os.environ["ZENOH_RUNTIME"] = runtime
    try:
        return zenoh.open(conf)
    finally:
        if ours:
            if before is None:
                os.environ.pop("ZENOH_RUNTIME", None)
            else:
                os.environ["ZENOH_RUNTIME"] = before


CLOSE_WAIT_S = 15.0
"""How long :func:`open_session` waits for a session's close (zenoh's own close gives up after
10 s with an error; a larger router was seen not returning for minutes)."""


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a currently free port (for tests and default runs)."""
    return free_endpoints(1, host)[0]


def free_endpoints(count: int, host: str = "127.0.0.1") -> list[str]:
    """``count`` distinct free TCP endpoints: all sockets are held until every port is chosen."""
    socks = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        return [f"tcp/{host}:{s.getsockname()[1]}" for s in socks]
    finally:
        for s in socks:
            s.close()


class CachingPublisher:
    """A Zenoh advanced publisher keeping its last ``samples`` for late subscribers (a restarted
    recorder), with what callers use of a plain ``zenoh.Publisher`` (``put``, ``key_expr``,
    ``matching_status``, ``undeclare``)."""

    def __init__(self, session: zenoh.Session, key: str, samples: int) -> None:
        self._session, self._key = session, key
        self._plain: zenoh.Publisher | None = None
        self._adv = zenoh.ext.declare_advanced_publisher(
            session, key, congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zenoh.ext.CacheConfig(samples),
            # Sequence numbers instead of timestamps (which need the session's timestamping);
            # no heartbeats: nothing is sent besides the samples.
            sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None))

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        self._adv.put(payload, attachment=attachment)

    @property
    def key_expr(self) -> zenoh.KeyExpr:
        return self._adv.key_expr

    @property
    def matching_status(self) -> Any:
        """Whether a subscriber matches the key (an advanced publisher has no such query: a plain
        publisher on the same key, declared on first use, answers it). A ``zenoh.MatchingStatus``
        (``.matching``) at run time; zenoh's stubs (1.10) say ``bool``, hence ``Any``."""
        if self._plain is None:
            self._plain = self._session.declare_publisher(self._key)
        return self._plain.matching_status

    def undeclare(self) -> None:
        if self._plain is not None:
            self._plain.undeclare()
        self._adv.undeclare()


Payload = bytes  # Outbox's methods cannot name the type: it has a field called bytes


@dataclass
class Outbox:
    """Publishes encoded messages and counts messages, bytes and the last sequence per key.

    Each key's publisher is a Zenoh advanced publisher that keeps its last ``cache`` samples
    (default :func:`publisher_cache`) for a recorder that subscribes later (after a crash) and
    numbers them (sample-miss detection without heartbeats: no extra traffic); ``cache`` 0
    declares plain publishers. With ``shared`` (a group process's one
    :class:`~deepteams.common.runtime.cache.ProcessCache`) nothing is declared: the puts go straight
    from the session (:class:`~deepteams.common.runtime.cache.SessionPut`) and the samples are kept
    in ``shared``.

    :meth:`persist` journals every put (:mod:`deepteams.common.runtime.journal`, one write,
    before the put), from which a restarted process continues its counts and sequence numbers:
    its closing Report then counts the whole run's messages, the killed process's too.
    """

    session: zenoh.Session
    sender: int
    messages: int = 0
    bytes: int = 0
    per_key: dict[str, list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0, -1]))
    cache: int = field(default_factory=publisher_cache)
    _publishers: dict[str, zenoh.Publisher | CachingPublisher | SessionPut] = field(default_factory=dict)
    _seq: dict[str, int] = field(default_factory=dict)
    killed_last: dict[str, list[int]] = field(default_factory=dict)  # key -> last seq of each killed process
    shared: ProcessCache | None = None  # the process's one cache (a group): session puts then
    journal: Journal | None = None  # every put, before it leaves (common/runtime/journal.py)
    restored: RestoredCache | None = None  # a killed predecessor's last samples, served

    def persist(self, journal: Journal, *, resume: JournalView | None = None, keep=None) -> None:
        """Journal every put in ``journal``; ``resume``: what killed processes of this one
        journaled, whose counts, sequence numbers and last samples (for a late recorder) go on
        (``keep``: a predicate on keys, the part of a group's journal that is this agent's)."""
        self.journal = journal
        if not resume:
            return
        self.killed_last = resume.killed_last(keep)
        for key, (count, size, last) in resume.per_key(keep).items():
            self.per_key[key] = [count, size, last]
            self._seq[key] = max(self._seq.get(key, 0), last, count)
            # The killed process's last message on this key may still have been in Zenoh's
            # send queue: if the recording lacks it, it was lost with the process.
            self.killed_last.setdefault(key, []).append(last)
        self.messages = sum(count for count, _, _ in self.per_key.values())
        self.bytes = sum(size for _, size, _ in self.per_key.values())
        if self.cache > 0 and self.shared is None and self.restored is None and self.session is not None:
            kept = {k: v for k, v in resume.last_sent(self.cache).items() if keep is None or keep(k)}
            if kept:
                self.restored = RestoredCache(self.session, kept)

    def close(self) -> None:
        """Write what the journal holds and close it (later puts reopen it)."""
        if self.journal is not None:
            self.journal.flush()
            self.journal.close()

    def next_seq(self, key: str) -> int:
        """Sequence numbers count per key from 1, so a reader can spot gaps per channel."""
        seq = self._seq.get(key, 0) + 1
        self._seq[key] = seq
        return seq

    def publisher(self, key: str) -> zenoh.Publisher | CachingPublisher | SessionPut:
        pub = self._publishers.get(key)
        if pub is None:
            if self.shared is not None:
                pub = SessionPut(self.session, key)
            elif self.cache > 0:
                pub = CachingPublisher(self.session, key, self.cache)
            else:
                pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
        return pub

    def put(self, key: str, msg: Message) -> int:
        return self.put_payload(key, encode(msg), msg.seq)

    def put_payload(self, key: str, payload: Payload, seq: int) -> int:
        """:meth:`put` of a message already encoded, ``seq`` its sequence number."""
        if self.journal is not None:  # on disk before anyone can have seen it
            self.journal.sent(key, seq, payload)
        if self.shared is None:
            self.publisher(key).put(payload)
        else:
            self.publisher(key).put(payload, attachment=CACHED)
            self.shared.add(key, payload)
        self.messages += 1
        self.bytes += len(payload)
        entry = self.per_key[key]
        entry[0] += 1
        entry[1] += len(payload)
        entry[2] = seq
        return len(payload)

    def published_per_key(self) -> dict[str, int]:
        return {k: v[0] for k, v in self.per_key.items()}

    def counters(self) -> dict:
        return {"messages": self.messages, "bytes": self.bytes,
                "per_key": {k: {"messages": v[0], "bytes": v[1], "last_seq": v[2]}
                            for k, v in self.per_key.items()}}


class Inbox:
    """One queue for everything a process listens to; callbacks only enqueue (never block)."""

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue = queue.SimpleQueue()

    def subscribe(self, session: zenoh.Session, key: str, tag: str):
        q = self.queue
        if "*" in key or "$" in key:
            def on_sample(sample: zenoh.Sample) -> None:
                q.put((tag, str(sample.key_expr), sample.payload.to_bytes()))
        else:  # an exact key: every sample is on it (no key expression to format per sample)
            def on_sample(sample: zenoh.Sample) -> None:
                q.put((tag, key, sample.payload.to_bytes()))

        return session.declare_subscriber(key, on_sample)

    def liveliness(self, session: zenoh.Session, key: str):
        q = self.queue

        def on_token(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            q.put(("alive" if alive else "gone", str(sample.key_expr), b""))

        return session.liveliness().declare_subscriber(key, on_token, history=True)

    def get(self, timeout: float | None):
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def wake(self) -> None:
        self.queue.put(("wake", "", b""))


def send_report(out: Outbox, key: str, sender: int, step: int) -> None:
    """The closing Report: what this process published, per key (the report itself included)."""
    import json
    import time

    seq = out.next_seq(key)
    per_key = out.published_per_key()
    per_key[key] = per_key.get(key, 0) + 1
    out.put(key, Report(sender, step, seq, time.time_ns(), published=out.messages + 1,
                        bytes=out.bytes, last_seq=seq, per_key=json.dumps(per_key)))
