"""One cache for every key a process publishes: what a group of agents keeps for a restarted recorder.

A process of one agent publishes on a few keys, each through a Zenoh advanced publisher with its
own cache (deepteams.common.runtime.bus.CachingPublisher): each is a publisher and a queryable the
router has to match against everything it holds, so a group process of K agents declared 3K
queryables and 10^4 grouped agents made the router's work at launch quadratic in n. A group
process instead puts straight from its session (:class:`SessionPut`: no publisher, hence no
interest declared either) and keeps the last samples of all its keys here, behind one
queryable (a 10^4-agent, K = 500 run, benchmarks/bench_group.py: 22-24 s, against 42.6 s
with a declared publisher per key and 57-247 s with an advanced publisher and its cache per
key), answering the recorder's history query
(deepteams.broker.recording.loop.history_selector) like the advanced publishers' caches do:
the last ``_max`` samples of each key, replied on the publication keys.

The recorder drops a cached sample it already has (broker/recording/dedup.py) only if it knows
the sample may come again: the live samples of such a publisher carry the attachment
:data:`CACHED` (an advanced publisher's carry Zenoh source info instead), and every reply to a
history query is taken as cached.
"""

from __future__ import annotations

import threading
from collections import deque

import zenoh

__all__ = ["CACHED", "ProcessCache", "SessionPut", "cache_key", "history_max"]

CACHED = b"c"
"""Attachment of a live sample whose publisher keeps it in a :class:`ProcessCache`."""


def history_max(query: zenoh.Query, default: int) -> int:
    """The samples per key a history query asks for (its ``_max``), ``default`` without one."""
    try:
        return int(query.parameters.get("_max") or default)
    except ValueError:
        return default


def cache_key(root: str, zid: str) -> str:
    """The queryable's key: under ``<root>/@adv/``, so the recorder's ``<root>/**/@adv/**`` meets it."""
    from deepteams.common.wire import Keys

    return Keys.of_root(root).process_cache(zid)


class ProcessCache:
    """The last ``samples`` payloads per key (:meth:`add`), served to history queries.

    Memory: ``samples`` payloads per key (about 100-600 bytes each). The replies are sent from
    Zenoh's thread that delivers the query; :meth:`add` runs on the publishing thread.
    """

    def __init__(self, session: zenoh.Session, root: str, samples: int) -> None:
        self.samples = samples
        self._kept: dict[str, deque[bytes]] = {}
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(cache_key(root, str(session.info.zid)), self._answer)

    def add(self, key: str, payload: bytes) -> None:
        kept = self._kept.get(key)
        if kept is None:
            with self._lock:  # a new key: not while a query copies the dict
                kept = self._kept[key] = deque(maxlen=self.samples)
        kept.append(payload)  # atomic, as is the copy a query takes (one C call each)

    def _answer(self, query: zenoh.Query) -> None:
        most = history_max(query, self.samples)
        with self._lock:
            held = [(key, list(kept)[-most:] if most > 0 else []) for key, kept in self._kept.items()]
        for key, payloads in held:
            for payload in payloads:
                try:
                    query.reply(key, payload, attachment=CACHED)
                except zenoh.ZError:  # the querier went away: nothing left to answer
                    return

    def undeclare(self) -> None:
        self._queryable.undeclare()


class SessionPut:
    """Puts on ``key`` straight from the session, with no publisher declared: what a group's
    agents publish through (the :class:`~deepteams.common.runtime.bus.Outbox` interface: ``put``,
    ``key_expr``, ``undeclare``). A declared publisher makes its session register an interest
    in the key's subscribers with the router, which matches every later declaration (each
    agent's token, each queryable) against all of them: 3 per agent, 30000 at 10^4 agents."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._session, self.key_expr = session, zenoh.KeyExpr(key)

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        self._session.put(self.key_expr, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                          attachment=attachment)

    def undeclare(self) -> None:
        """A no-op, for the Outbox's interface: nothing was declared."""
