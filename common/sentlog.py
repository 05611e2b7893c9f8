"""What a process published, kept on disk: the cache its restart serves to the recorder.

Every publisher keeps its last samples per key in memory (``deepteams.common.bus.Outbox``)
for a restarted recorder's history query. A process killed while the recorder is down (or
before its successor's query reached it) took those samples with it, and what it published
meanwhile was in no recording (measured: a 20-agent run with five agent kills and a recorder
kill lost 2-20 states of one agent in 4 of 8 runs under load). So a process that keeps a
per-key cache (not a group of ``--agents-per-process``) also appends each published payload
to ``RUN_DIR/agents/<i>.sent`` (``server.sent``) as ``[u32 record length][u16 key
length][key][payload]``, one ``write`` per put, and its restart serves the last samples per
key of its predecessors (:func:`read_sent`) from one queryable per key under
``<key>/@adv/restored`` (:class:`RestoredCache`), which the recorder's history queries reach
like the advanced publishers' caches (replies on the key itself, which the access control
already allows the process): the one a new recorder sends, and the one it sends for a
restarted agent's keys when its token appears (broker/recording/loop.py). A record cut by a
kill is ignored; a log that cannot be written (a full disk) stops, and the puts go on.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "0.sent"
>>> log = SentLog(p)
>>> for i in range(5):
...     log.append("k/a", b"a%d" % i)
>>> log.append("k/b", b"b0"); log.close()
>>> with open(p, "ab") as f:
...     _ = f.write(b"\\x09\\x00")  # a record cut short
>>> {k: list(v) for k, v in read_sent(p, keep=2).items()}
{'k/a': [b'a3', b'a4'], 'k/b': [b'b0']}
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections import deque
from pathlib import Path

import zenoh

from deepteams.common.cache import history_max

__all__ = ["SentLog", "RestoredCache", "read_sent", "restored_key"]

_HEAD = struct.Struct("<IH")  # record length (after these 4 bytes), key length


def restored_key(key: str) -> str:
    """The queryable of ``key``'s restored samples, where ``<root>/**/@adv/**`` meets it."""
    return f"{key}/@adv/restored"


class SentLog:
    """Append-only: one record per published sample."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None
        self._keys: dict[str, bytes] = {}
        self.failed: str | None = None  # why the log stopped (a full disk, say): puts go on

    def append(self, key: str, payload: bytes) -> None:
        if self.failed is not None:
            return
        k = self._keys.get(key)
        if k is None:
            k = self._keys[key] = key.encode()
        try:
            if self._fd is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            os.write(self._fd, _HEAD.pack(2 + len(k) + len(payload), len(k)) + k + payload)
        except OSError as exc:  # no single put may kill the process: the log is what is lost
            self.failed = f"{self.path}: {exc}"
            self.close()

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None


def read_sent(path: Path, keep: int) -> dict[str, deque[bytes]]:
    """The last ``keep`` payloads per key in ``path`` ({} if absent or unreadable)."""
    try:
        raw = Path(path).read_bytes()
    except OSError:
        return {}
    out: dict[str, deque[bytes]] = {}
    at, end = 0, len(raw)
    while at + _HEAD.size <= end:
        size, klen = _HEAD.unpack_from(raw, at)
        body = at + 4
        if size < 2 + klen or body + size > end:
            break  # cut by a kill (or not this format): what came before stands
        try:
            key = raw[body + 2:body + 2 + klen].decode()
        except UnicodeDecodeError:
            break
        kept = out.get(key)
        if kept is None:
            kept = out[key] = deque(maxlen=max(keep, 0))
        kept.append(raw[body + 2 + klen:body + size])
        at = body + size
    return {k: v for k, v in out.items() if v}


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
