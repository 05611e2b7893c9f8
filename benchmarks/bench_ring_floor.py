"""The messaging floor of consensus rounds: a bare Zenoh ring of n peer processes.

    .venv/bin/python benchmarks/bench_ring_floor.py [--n 100] [--rounds 400]

n forked processes, one Zenoh peer session each, wired like ``--mode consensus --topology ring``
(each listens on its own loopback endpoint and connects to its lower-id neighbours, no
scouting). Every round each publishes one small value on its own key and waits for the same
round's value of both neighbours (subscriber callbacks hand the bytes to a queue, as the
consensus node does). Nothing else happens, so its rounds/s bounds what ``deepteams run --mode
consensus`` can reach on this machine; benchmarks/bench_consensus.py prints the run against it.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import struct
import time

import zenoh

from deepteams.common.bus import free_endpoints, make_config

WARMUP = 20


def _peer(i: int, n: int, endpoints: list[str], rounds: int, w: int) -> None:
    nbrs = sorted({(i - 1) % n, (i + 1) % n} - {i})
    conf = make_config("peer", listen=[endpoints[i]], connect=[endpoints[j] for j in nbrs if j < i])
    with zenoh.open(conf) as s:
        q: queue.SimpleQueue = queue.SimpleQueue()
        subs = [s.declare_subscriber(f"ring/{j}", lambda smp: q.put(smp.payload.to_bytes())) for j in nbrs]
        seen: set[str] = set()
        live = s.liveliness().declare_subscriber(
            "ringalive/*", lambda smp: q.put(str(smp.key_expr).encode()), history=True)
        token = s.liveliness().declare_token(f"ringalive/{i}")
        want = {f"ringalive/{j}" for j in nbrs}
        pub = s.declare_publisher(f"ring/{i}", congestion_control=zenoh.CongestionControl.BLOCK)
        got: dict[int, int] = {}
        while not want <= seen:  # the neighbours' tokens: their subscriptions reached us too
            item = q.get()
            if item.startswith(b"ringalive/"):
                seen.add(item.decode())
            else:
                r = struct.unpack("<qd", item)[0]
                got[r] = got.get(r, 0) + 1
        t0 = 0.0
        for r in range(rounds):
            if r == WARMUP:
                t0 = time.perf_counter()
            pub.put(struct.pack("<qd", r, 0.5))
            while got.get(r, 0) < len(nbrs):
                item = q.get()
                if not item.startswith(b"ringalive/"):
                    k = struct.unpack("<qd", item)[0]
                    got[k] = got.get(k, 0) + 1
            del got[r]
        rate = (rounds - WARMUP) / (time.perf_counter() - t0)
        os.write(w, (json.dumps(rate) + "\n").encode())
        time.sleep(0.5)  # neighbours may still wait for our last round
        token.undeclare()
        live.undeclare()
        for sub in subs:
            sub.undeclare()


def ring(n: int = 100, rounds: int = 400) -> float:
    """Rounds per second of the bare ring (the median over its processes)."""
    endpoints = free_endpoints(n)
    r, w = os.pipe()
    kids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                os.close(r)
                _peer(i, n, endpoints, rounds, w)
            except BaseException:
                code = 1
            os._exit(code)
        kids.append(pid)
    os.close(w)
    with os.fdopen(r) as f:
        rates = [float(line) for line in f]
    for pid in kids:
        os.waitpid(pid, 0)
    if len(rates) != n:
        raise RuntimeError(f"only {len(rates)} of {n} ring peers finished")
    return sorted(rates)[n // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=400)
    args = ap.parse_args()
    print(f"bare Zenoh ring of {args.n} peer processes: {ring(args.n, args.rounds):.1f} rounds/s")


if __name__ == "__main__":
    main()
