"""A killed predecessor's last samples, served to a restarted recorder's history queries.

Every publisher keeps its last samples per key in memory (an advanced publisher's cache, or a
group's :class:`~deepteams.common.runtime.cache.ProcessCache`) for a restarted recorder. A process
killed while the recorder was down took them with it, so a restart serves the last samples
per key its predecessors journaled (:meth:`~deepteams.common.runtime.journal.JournalView.last_sent`)
from one queryable per key under ``<key>/@adv/restored``, which the recorder's history queries
reach like the advanced publishers' caches (replies on the key itself, which the access
control already allows the process).
"""

from __future__ import annotations

from collections import deque

import zenoh

from deepteams.common.runtime.cache import history_max
from deepteams.common.wire import Keys

__all__ = ["RestoredCache", "restored_key"]


def restored_key(key: str) -> str:
    """The queryable of ``key``'s restored samples, where ``<root>/**/@adv/**`` meets it."""
    return Keys.restored(key)


class RestoredCache:
    """A killed predecessor's last samples, served to history queries (``_max`` honoured), one
    queryable per key; replies on the key, as an advanced publisher's cache gives them."""

    def __init__(self, session: zenoh.Session, samples: dict[str, deque[bytes]]) -> None:
        self._samples: dict[str, list[bytes]] = {}
        self._queryables = []
        for key, payloads in samples.items():  # a key Zenoh refuses (a damaged file): skipped
            try:
                self._queryables.append(session.declare_queryable(restored_key(key), self._answerer(key)))
            except (zenoh.ZError, ValueError):
                continue
            self._samples[key] = list(payloads)

    def _answerer(self, key: str):
        def answer(query: zenoh.Query) -> None:
            payloads = self._samples[key]
            most = history_max(query, len(payloads))
            for payload in payloads[-most:] if most > 0 else []:
                try:
                    query.reply(key, payload)
                except zenoh.ZError:  # the querier went away
                    return
        return answer
