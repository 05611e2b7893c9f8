"""Duplicates: the same message recorded twice, dropped once and counted.

Why there are any
    Every publisher keeps its last samples per key (``deepteams.common.runtime.bus.PUBLISHER_CACHE``)
    and the recorder's subscription asks for them when it starts, so a recorder restarted
    after a crash gets what it missed while it was down, and again what its predecessor had
    already written. Those second copies are duplicates.

What a duplicate is
    A message is identified by its key, its ``seq`` (numbered per key from 1 by its sender)
    and its sender's ``stamp_ns``. ((Key, seq) alone is not enough: a restarted sender numbers
    its keys from 1 again, with new stamps, and its messages are new ones.) A sample with the
    identity and the bytes of a message that can be sent again is a duplicate:

    - in the recorder: of a message of an earlier segment (the recorder seeds its
      :class:`Seen` with them: the recovered file of the recorder it replaces), or of a sample
      it received in this segment from a caching publisher (a reply to the history query, or
      a live sample with Zenoh source info or the process cache's attachment,
      ``deepteams.common.runtime.cache``: one published after the recorder subscribed and before the
      caches answered its history query comes both live and as a reply);
    - in :func:`deepteams.broker.replay.iter_raw` (hence ``deepteams replay`` and
      ``deepteams analyze``): of a message of an earlier segment.

    Samples of plain publishers (``deepteams replay --loop`` sends the same bytes pass after
    pass) are never duplicates within a segment. A duplicate is not written by the recorder,
    not read back, not a message in any count and not a consistency violation; it is counted
    apart (``duplicates`` in the recorder report's totals and per channel, and in ``deepteams
    analyze --json``). The same identity with other bytes is not a duplicate but a conflict
    (a sender reusing a number, or a forgery): kept, counted as ``conflicts``; the history
    checker compares its content. Payloads without a readable header (malformed) are never
    duplicates: each one counts as malformed.
"""

from __future__ import annotations

from deepteams.common.wire import message_id

__all__ = ["message_id", "Seen"]


class Seen:
    """The identities met so far: :meth:`first` says whether a sample is new.

    Memory: one dict entry per distinct message (about 150 bytes).
    """

    def __init__(self) -> None:
        self._ids: dict[tuple[str, int, int], int] = {}
        self.duplicates = 0
        self.conflicts = 0

    def first(self, key: str, payload: bytes, *, add: bool = True) -> bool:
        """False for a duplicate of a sample seen (added) before: same key, seq, stamp and bytes.

        ``add``: remember this sample (if new) so that its copies are duplicates.
        """
        mid = message_id(payload)
        if mid is None:
            return True
        ident = (key, mid[0], mid[1])
        digest = hash(payload)
        old = self._ids.get(ident)
        if old is None:
            if add:
                self._ids[ident] = digest
            return True
        if old == digest:
            self.duplicates += 1
            return False
        self.conflicts += 1
        return True

    def first_id(self, key: str, mid: tuple[int, int] | None, payload: bytes, *, add: bool = True) -> bool:
        """:meth:`first` of a sample whose header ``mid`` = (seq, stamp_ns) was read already
        (the recorder decodes first: one parse of the payload, not two)."""
        if mid is None:
            return True
        ident = (key, mid[0], mid[1])
        old = self._ids.get(ident)
        if old is None:
            if add:
                self._ids[ident] = hash(payload)
            return True
        if old == hash(payload):
            self.duplicates += 1
            return False
        self.conflicts += 1
        return True

    def contains(self, key: str, payload: bytes) -> bool:
        """Whether this sample (identity and bytes) was added before; counts nothing."""
        mid = message_id(payload)
        return mid is not None and self._ids.get((key, mid[0], mid[1])) == hash(payload)

    def add(self, key: str, payload: bytes) -> None:
        """Remember a sample without counting anything (its copies are duplicates from now on)."""
        mid = message_id(payload)
        if mid is not None:
            self._ids.setdefault((key, mid[0], mid[1]), hash(payload))

    def ids(self) -> list[tuple[str, int, int]]:
        """Every message held, as (key, seq, stamp_ns)."""
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)
