"""Registration by flooding: every consensus peer learns every agent's exact registration.

Every agent floods its registration entry (c_i, gamma_i, r_i) along the graph. In each of
``R`` (the diameter) rounds a node forwards the entries it has learnt and not forwarded yet
(round 0: its own), as Round messages of the registration step on its round key
(z = [chunks, chunk, id, c, gamma, r, id, ...], at most FLOOD_FLOATS numbers each), so after
the diameter of rounds every node knows all n registrations and computes the public parameters
as the cloud server does: the same bits.

On time, a node learns entry a in round d(a) - 1 (d: its distance to agent a) and forwards it
in round d(a); the entries of the last round are at distance R and nobody needs them from it.
A neighbour's message that comes after its round's timeout is merged at the end of a later
round, and what it brings is forwarded in the next round like any other new entry. Entries a
node learns after round d(a) - 1 (late, or late upstream) and too late for the R rounds are
forwarded in extra rounds (tags R, R + 1, ...) as soon as they are learnt, until the node knows
all n; so every entry still reaches everyone, however late, through every node it passes. On
time no extra round is sent: exactly R messages (of one chunk for small teams) per node.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from deepteams.common.errors import ProtocolError
from deepteams.common.runtime.bus import Outbox
from deepteams.common.wire import Keys, Round

__all__ = ["FLOOD_FLOATS", "FloodPeer", "hops", "run_flood"]

FLOOD_FLOATS = 16384  # numbers per registration flood message (far below the wire's caps)

# the buffered flood messages: (step, round) -> sender -> chunk -> z
Buffered = dict[tuple[int, int], dict[int, dict[int, tuple[float, ...]]]]


class FloodPeer(Protocol):
    """What the flood needs of a consensus node (deepteams.consensus.node.Node)."""

    i: int
    nbrs: list[int]
    keys: Keys
    out: Outbox
    sent: dict[tuple[int, int], list[tuple[float, ...]]]
    flood_buf: Buffered
    late: int
    dropped: int

    def forget(self, step: int) -> None: ...

    def pump(self, timeout: float, missing: int = 0) -> None: ...


def hops(adj: np.ndarray, i: int) -> np.ndarray:
    """Every agent's distance to agent ``i`` along the graph ``adj`` (n, n), in edges.

    >>> from deepteams.common.model.graphs import path
    >>> hops(path(4), 1).tolist()
    [1, 0, 1, 2]
    """
    adj = np.asarray(adj, dtype=bool)
    dist = np.full(adj.shape[0], -1)
    frontier = np.zeros(adj.shape[0], dtype=bool)
    frontier[i] = True
    d = 0
    while frontier.any():
        dist[frontier] = d
        frontier = adj[frontier].any(axis=0) & (dist < 0)
        d += 1
    return dist


def run_flood(peer: FloodPeer, step: int, mine: tuple[float, ...], R: int, n: int, width: int,
              timeout: float, adj: np.ndarray,
              check: Callable[[int, tuple[float, ...]], None] | None = None) -> dict[int, tuple[float, ...]]:
    """R flooding rounds from this agent's entry ``mine`` (``width`` numbers): every agent's.

    ``timeout`` bounds the wait for the neighbours in each round; ``adj`` is the graph.
    ``check(a, entry)`` raises ProtocolError for an entry to refuse. A registration still
    incomplete ``timeout`` after the last round and after the last entry learnt since (at
    most R timeouts after the last round) fails the run.
    """
    known: dict[int, tuple[float, ...]] = {peer.i: tuple(mine)}
    dist = hops(adj, peer.i)
    buf = peer.flood_buf
    for stale in [k for k in buf if k[0] > step]:  # stragglers of past registrations
        del buf[stale]
    peer.forget(step)
    per = max(1, (FLOOD_FLOATS - 2) // (width + 1))
    key = peer.keys.round(peer.i)

    def merge(upto: int | None) -> list[int]:
        """The entries new to us in the buffered messages of rounds <= ``upto`` (None: all)."""
        learnt = []
        for r in sorted(k[1] for k in buf if k[0] == step and (upto is None or k[1] <= upto)):
            got = buf.pop((step, r))
            for j in sorted(got):
                for z in (got[j][c] for c in sorted(got[j])):
                    body = z[2:]
                    if len(body) % (width + 1):
                        peer.dropped += 1
                        continue
                    for s in range(0, len(body), width + 1):
                        a, entry = body[s], body[s + 1:s + 1 + width]
                        if a != int(a) or not 0 <= a < n:
                            peer.dropped += 1
                            continue
                        a = int(a)
                        if a in known:
                            continue
                        if check is not None:
                            try:
                                check(a, entry)
                            except ProtocolError:
                                peer.dropped += 1
                                continue
                        known[a] = entry
                        learnt.append(a)
        return sorted(learnt)

    def send(r: int, new: list[int]) -> None:
        groups = [new[s:s + per] for s in range(0, len(new), per)] or [[]]
        zs = []
        for c, group in enumerate(groups):
            z = [float(len(groups)), float(c)]
            for a in group:
                z.append(float(a))
                z.extend(known[a])
            zs.append(tuple(z))
        peer.sent[(step, r)] = zs
        for z in zs:
            peer.out.put(key, Round(peer.i, step, peer.out.next_seq(key), time.time_ns(), round=r, z=z))

    new = [peer.i]
    for r in range(R):
        send(r, new)
        deadline = time.monotonic() + timeout
        while True:
            got = buf.get((step, r), {})
            waiting = [j for j in peer.nbrs
                       if j not in got or len(got[j]) < int(next(iter(got[j].values()))[0])]
            if not waiting:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                peer.late += len(waiting)
                break
            peer.pump(min(remaining, 0.25), len(waiting))
        new = merge(r)  # this round's messages and the late ones of earlier rounds
    # After the last round: only what was learnt behind time (round >= its distance) is due.
    new = [a for a in new if dist[a] <= R - 1]
    end = time.monotonic()
    deadline, r = end + timeout, R
    while True:
        new += merge(None)  # late messages of any round, and neighbours' extra rounds
        if new:  # forwarded even once complete: a neighbour may still miss them
            send(r, sorted(new))
            new, r = [], r + 1
            deadline = max(deadline, min(time.monotonic() + timeout, end + R * timeout))
        if len(known) >= n:
            return known
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            missing = sorted(set(range(n)) - set(known))
            raise TimeoutError(f"agent {peer.i}: registration incomplete, {len(missing)} agents "
                               f"unknown (first {missing[:5]})")
        peer.pump(min(remaining, 0.25), 1)
