"""Zenoh sessions in child processes (zenoh_node.py), driven line by line, for the security tests.

Every wait is for a line the child prints, bounded by a deadline; a child is ended through its
own handle only.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

__all__ = ["Node", "OPEN_S", "STEP_S", "FAIL_CONNECT_MS"]

HELPER = Path(__file__).with_name("zenoh_node.py")
OPEN_S = 20.0  # a session opens (or fails) within this
STEP_S = 5.0  # one command is acknowledged within this
FAIL_CONNECT_MS = 2000  # a client that cannot connect gives up after this


class Node:
    """One Zenoh session in a child process; ``lines`` holds every event seen so far."""

    def __init__(self, **spec) -> None:
        self.proc = subprocess.Popen([sys.executable, str(HELPER), json.dumps(spec)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.events.put(line.rstrip("\n"))
        self.events.put(None)

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc) -> None:
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:  # only our own child, by its handle
            self.proc.kill()
            self.proc.wait(timeout=15)

    def expect(self, pred, timeout: float) -> str | None:
        """The first new line satisfying ``pred`` within ``timeout`` s, else None."""
        for line in self.lines:
            if pred(line):
                return line
        return self.wait_new(pred, timeout)

    def wait_new(self, pred, timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.events.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:
                return None
            self.lines.append(line)
            if pred(line):
                return line
        return None

    def opened(self) -> str:
        line = self.expect(lambda s: s.startswith(("OPEN", "FAIL")), OPEN_S)
        assert line is not None, "the session neither opened nor failed in time"
        return line

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        ack = self.wait_new(lambda s: s.startswith(("OK ", "FAIL")), STEP_S)
        assert ack == f"OK {command}", (command, ack, self.proc.poll())

    def binary(self, key: str) -> list[bytes]:
        """The payloads received so far on ``key`` by a ``bsub`` subscription, in order."""
        prefix = f"GOTB {key} "
        return [bytes.fromhex(line[len(prefix):]) for line in self.lines if line.startswith(prefix)]

    def got(self, key: str, text: str | None = None) -> bool:
        want = f"GOT {key}" if text is None else f"GOT {key} {text}"
        return any(line == want or (text is None and line.startswith(want + " "))
                   for line in self.lines)
