"""The consensus node's inbox: one wakeup per round.

Subscriber callbacks only take the bytes, append ``(j, payload)`` to a deque (``j``: the
neighbour, an int, so the main thread needs no tag to parse) and signal the main thread once
the messages it waits for have all arrived (:meth:`RoundMailbox.arm`). Liveliness changes and
:meth:`RoundMailbox.wake` (a signal handler) are rare: they signal at once, without the lock,
so a signal arriving while the main thread holds it in :meth:`RoundMailbox.arm` cannot
deadlock.

The callbacks run on zenoh-python's default Python thread per subscriber. With them on
Zenoh's receiving thread instead (``zenoh.handlers.Callback(..., indirect=False)``) the n = 100
ring ran slower (24-38 rounds/s against 43-52 in the same period, at the same CPU per round),
probably because that thread then waits for the GIL while the main thread holds it, and
every sample behind it waits too.

Items are ``(j, payload)`` for a round message of neighbour ``j``, and ``("alive", key)``,
``("gone", key)``, ``("stop", payload)`` (the broker's ctl/stop across hosts) or ``("wake", "")``
otherwise.
"""

from __future__ import annotations

import queue
import threading
from collections import deque

import zenoh

__all__ = ["RoundMailbox"]


class RoundMailbox:
    """Round messages and liveliness changes in arrival order; ``arm(k)``: wake me after k more
    round messages, unless some are already queued (then False: drain first)."""

    def __init__(self) -> None:
        self.items: deque = deque()
        self.signal: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.need = 0

    def subscribe(self, session: zenoh.Session, key: str, j: int):
        """Neighbour ``j``'s round key; its samples arrive as ``(j, payload)``."""
        items, lock, fire = self.items, self.lock, self.signal.put

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with lock:
                items.append((j, payload))
                self.need -= 1
                done = self.need == 0
            if done:
                fire(None)

        return session.declare_subscriber(key, on_sample)

    def _push(self, item) -> None:
        # No lock: deque.append and SimpleQueue.put are atomic and reentrant, so a signal
        # handler (wake) may call this while the main thread holds the lock in arm().
        self.items.append(item)
        self.signal.put(None)

    def liveliness(self, session: zenoh.Session, key: str):
        """Tokens under ``key`` (with history): ``("alive", key)`` and ``("gone", key)`` items."""
        push = self._push

        def on_token(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            push(("alive" if alive else "gone", str(sample.key_expr)))

        return session.liveliness().declare_subscriber(key, on_token, history=True)

    def control(self, session: zenoh.Session, key: str):
        """The broker's run control on ``key``: ``("stop", payload)`` items (rare: signalled at once)."""
        push = self._push

        def on_sample(sample: zenoh.Sample) -> None:
            push(("stop", sample.payload.to_bytes()))

        return session.declare_subscriber(key, on_sample)

    def wake(self) -> None:
        self._push(("wake", ""))

    def arm(self, k: int) -> bool:
        with self.lock:
            if self.items:
                return False
            self.need = k
            return True

    def wait(self, timeout: float) -> bool:
        """Until signalled (True) or ``timeout`` seconds (False)."""
        try:
            self.signal.get(timeout=timeout)
        except queue.Empty:
            return False
        return True
