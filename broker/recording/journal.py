"""The recorder's journal: every received sample appended to a file before it is queued.

A SIGKILLed recorder loses what it held in memory: the samples still in its queue (under load
it runs behind Zenoh by up to a second) and the open chunk of its MCAP writer (up to 0.2 s).
The publishers' caches give most of it back to the next recorder, but not what a sender that
died in between had published. The journal closes that hole: Zenoh's callbacks append each
sample to ``<segment>.wal`` (one ``write`` to the page cache, which survives the process) and
then queue it; whenever the recorder is idle with its queue empty and its file flushed, the
journal is emptied, so it holds at most the backlog and the open chunk. After a crash the next
recorder reads the killed segment's journal (:func:`read_journal`) and writes what the file
lacks into its own segment (:meth:`.recorder.Recorder.seed`); a finished recorder removes the
journals of its segment and of the ones it continued.

Format: records of ``<QIIB`` (receive time in ns, key length, payload length, cached flag),
the key (UTF-8) and the payload; a truncated last record is ignored.
"""

from __future__ import annotations

import os
import struct
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = ["Journal", "journal_path", "read_journal"]

_HEAD = struct.Struct("<QIIB")


def journal_path(segment: str | os.PathLike[str]) -> Path:
    """``run.mcap`` -> ``run.wal`` (``run.1.mcap`` -> ``run.1.wal``)."""
    return Path(segment).with_suffix(".wal")


class Journal:
    """Appends samples; :attr:`lock` orders an append with its queueing against :meth:`clear`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self.lock = threading.Lock()
        self.dirty = False
        self.failed = 0  # appends that could not be written (a full disk, say): reported at close

    def append(self, t_ns: int, key: str, payload: bytes, cached: bool) -> None:
        k = key.encode()
        os.write(self.fd, _HEAD.pack(t_ns, len(k), len(payload), int(cached)) + k + payload)
        self.dirty = True

    def clear(self) -> None:
        """Empty the journal (call with :attr:`lock` held, queue empty, file flushed)."""
        if self.dirty:
            os.ftruncate(self.fd, 0)
            self.dirty = False

    def close(self, *, remove: bool) -> None:
        if self.failed:
            print(f"deepteams record: {self.failed} samples were recorded but not journaled "
                  f"({self.path}: write failed); a crash meanwhile could have lost them", file=sys.stderr)
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        if remove:
            self.path.unlink(missing_ok=True)


def read_journal(path: str | os.PathLike[str]) -> Iterator[tuple[int, str, bytes, bool]]:
    """The records of a journal (none if it does not exist): (t_ns, key, payload, cached)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return
    pos = 0
    while pos + _HEAD.size <= len(data):
        t_ns, klen, plen, cached = _HEAD.unpack_from(data, pos)
        end = pos + _HEAD.size + klen + plen
        if end > len(data):
            break
        k = data[pos + _HEAD.size: pos + _HEAD.size + klen]
        try:
            key = k.decode()
        except UnicodeDecodeError:
            break
        yield t_ns, key, data[pos + _HEAD.size + klen: end], bool(cached)
        pos = end
