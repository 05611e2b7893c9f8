"""A process's counts file (``agents/<i>.out.json``, ``server.out.json``): what it published,
per key, kept on disk so that a restarted process continues the counts.

A JSON object ``{"run": ..., "killed_last": {key: [seq, ...]}, "per_key": {key: [messages,
bytes, last seq]}}``. Each key's three numbers have a fixed-width place in the file that one
small ``pwrite`` rewrites per put, never across a page boundary (one pwrite within a page
cannot be torn by a kill); when a key is new, a whole new file is written beside it and
renamed over it (one pwrite of several pages could be torn). The totals are the keys' sums.

``killed_last`` keeps each killed process's last sequence number per key: a message still in
Zenoh's send queue when a SIGKILL came never left the process, and :func:`lost_with_killed`
tells such a message from one lost on the way (a restarted agent publishes its state again).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["CountsFile", "lost_with_killed", "read_counts"]

SLOT = b"%20d, %20d, %20d"  # one key's messages, bytes and last sequence
SLOT_LEN = len(SLOT % (0, 0, 0))
PAGE = 4096


def read_counts(path: Path, run: str | None) -> dict:
    """What a process of ``run`` (None: of any run) left in ``path``: ``killed_last`` and
    ``per_key`` as written, ints, or {} where the file is unreadable, another run's or not of
    this form (a restarted process then counts from zero, as without a file)."""
    try:
        saved = json.loads(path.read_bytes().strip() or b"{}")
        if not isinstance(saved, dict) or (run is not None and saved.get("run") != run):
            return {}
        killed = {str(k): [int(s) for s in v] for k, v in saved.get("killed_last", {}).items()}
        per_key = {str(k): [int(c), int(b), int(last)]
                   for k, (c, b, last) in saved.get("per_key", {}).items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}
    return {"run": saved.get("run"), "killed_last": killed, "per_key": per_key}


class CountsFile:
    """The counts file of one process: :meth:`update` after every put."""

    def __init__(self, path: Path, run: str, killed_last: dict[str, list[int]]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.run, self.killed_last = path, run, killed_last
        self.fd: int | None = None
        self.slots: dict[str, int] = {}  # key -> offset of its numbers in the file

    def update(self, key: str, entry: list[int], per_key: dict[str, list[int]]) -> None:
        """``key``'s counts are now ``entry``; ``per_key``: every key's (for a new key's file)."""
        at = self.slots.get(key)
        if at is None or self.fd is None:
            self.rewrite(per_key)
        else:
            os.pwrite(self.fd, SLOT % (entry[0], entry[1], entry[2]), at)

    def rewrite(self, per_key: dict[str, list[int]]) -> None:
        """The whole file, written beside it and renamed over it, then kept open for the puts."""
        text = bytearray(b'{"run": %s, "killed_last": %s, "per_key": {'
                         % (json.dumps(self.run).encode(), json.dumps(self.killed_last).encode()))
        slots = {}
        for n, (key, (count, size, last)) in enumerate(per_key.items()):
            head = b'%s%s: [' % (b", " if n else b"", json.dumps(key).encode())
            at = len(text) + len(head)
            if at // PAGE != (at + SLOT_LEN - 1) // PAGE:  # spaces move it to the next page
                text += b" " * (PAGE - at % PAGE)
                at = len(text) + len(head)
            text += head
            slots[key] = at
            text += SLOT % (count, size, last) + b"]"
        text += b"}}"
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, text)
            os.replace(tmp, self.path)
        except BaseException:
            os.close(fd)
            raise
        self.close()
        self.fd, self.slots = fd, slots

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def lost_with_killed(out: Path, recorded: dict[str, set[int]]) -> int:
    """Messages that were the last of a killed process on their key and are not in the
    recording (``recorded``: key -> the sequence numbers recorded), from the counts files
    (``*.out.json``) under ``out``: they never left their process."""
    lost = 0
    for f in sorted(Path(out).rglob("*.out.json")):
        for key, seqs in read_counts(f, None).get("killed_last", {}).items():
            lost += sum(1 for s in set(seqs) if s not in recorded.get(key, set()))
    return lost
