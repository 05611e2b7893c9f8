"""The messaging floor of consensus rounds: a bare Zenoh ring of n peer processes.

    .venv/bin/python benchmarks/bench_ring_floor.py [--n 100] [--rounds 400] [--mailbox]

n forked processes, one Zenoh peer session each, configured exactly like ``--mode consensus
--topology ring`` without a recorder (``make_config("peer")``, each listens on its own free
loopback endpoint and connects to its lower-id neighbours, no scouting; plain publishers with
blocking congestion control, liveliness tokens with history). Every round each publishes one
small value on its own key and waits for the same round's value of both neighbours. Samples
reach the main thread through zenoh's default callbacks and one queue wakeup per message;
``--mailbox`` hands them over as the consensus node does (consensus/mailbox.py: one wakeup per
round). Nothing else happens (no encoding, no control), so its rounds/s bounds
what ``deepteams run --mode consensus`` can reach on this machine; benchmarks/bench_consensus.py
prints the run against it. Also printed: the CPU time per round of a peer process, all threads.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import struct
import time

import zenoh

from deepteams.common.runtime.bus import free_endpoints, make_config, use_lean_runtime
from deepteams.consensus.mailbox import RoundMailbox

WARMUP = 20


def _count(got: dict[int, int], payload: bytes) -> None:
    r = struct.unpack("<qd", payload)[0]
    got[r] = got.get(r, 0) + 1


def _peer(i: int, n: int, endpoints: list[str], rounds: int, w: int, use_queue: bool) -> None:
    nbrs = sorted({(i - 1) % n, (i + 1) % n} - {i})
    conf = make_config("peer", listen=[endpoints[i]], connect=[endpoints[j] for j in nbrs if j < i])
    use_lean_runtime()  # the consensus peers' Zenoh runtime (ZENOH_RUNTIME="()": zenoh's default)
    with zenoh.open(conf) as s:
        q: queue.SimpleQueue = queue.SimpleQueue()
        box = RoundMailbox()
        if use_queue:
            subs = [s.declare_subscriber(f"ring/{j}", lambda smp: q.put(smp.payload.to_bytes()))
                    for j in nbrs]
        else:
            subs = [box.subscribe(s, f"ring/{j}", j) for j in nbrs]
        live = box.liveliness(s, "ringalive/*")
        token = s.liveliness().declare_token(f"ringalive/{i}")
        want = {f"ringalive/{j}" for j in nbrs}
        seen: set[str] = set()
        pub = s.declare_publisher(f"ring/{i}", congestion_control=zenoh.CongestionControl.BLOCK)
        got: dict[int, int] = {}
        deadline = time.monotonic() + 120
        while not want <= seen:  # the neighbours' tokens: their subscriptions reached us too
            if time.monotonic() > deadline:
                raise TimeoutError(f"ring peer {i}: neighbours never appeared")
            if box.arm(-1):
                box.wait(0.25)
            while box.items:  # a neighbour may have started round 0 already
                tag, item = box.items.popleft()
                if type(tag) is int:
                    _count(got, item)
                elif tag == "alive":
                    seen.add(item)
        t0 = 0.0
        cpu0 = 0
        deadline = time.monotonic() + 600  # a lost message fails the benchmark, not hangs it
        for r in range(rounds):
            if r == WARMUP:
                t0, cpu0 = time.perf_counter(), time.process_time_ns()
            pub.put(struct.pack("<qd", r, 0.5))
            if use_queue:
                while got.get(r, 0) < len(nbrs):
                    _count(got, q.get())
            else:
                items = box.items
                while True:
                    while items:
                        tag, payload = items.popleft()
                        if type(tag) is int:
                            _count(got, payload)
                    missing = len(nbrs) - got.get(r, 0)
                    if missing <= 0:
                        break
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"ring peer {i}: round {r} never completed")
                    if box.arm(missing):
                        box.wait(0.25)
            got.pop(r, None)
        rate = (rounds - WARMUP) / (time.perf_counter() - t0)
        cpu_us = (time.process_time_ns() - cpu0) / 1e3 / (rounds - WARMUP)
        os.write(w, (json.dumps([rate, cpu_us]) + "\n").encode())
        time.sleep(0.5)  # neighbours may still wait for our last round
        token.undeclare()
        live.undeclare()
        for sub in subs:
            sub.undeclare()


def ring_stats(n: int = 100, rounds: int = 400, use_queue: bool = True) -> dict[str, float]:
    """Rounds per second of the bare ring and CPU microseconds per round of a peer process
    (all its threads), both the median over the processes."""
    endpoints = free_endpoints(n)
    r, w = os.pipe()
    kids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                os.close(r)
                _peer(i, n, endpoints, rounds, w, use_queue)
            except BaseException:
                code = 1
            os._exit(code)
        kids.append(pid)
    os.close(w)
    with os.fdopen(r) as f:
        rows = [json.loads(line) for line in f]
    for pid in kids:
        os.waitpid(pid, 0)
    if len(rows) != n:
        raise RuntimeError(f"only {len(rows)} of {n} ring peers finished")
    return {"rounds_per_s": sorted(a for a, _ in rows)[n // 2],
            "cpu_us_per_round": sorted(b for _, b in rows)[n // 2]}


def ring(n: int = 100, rounds: int = 400, use_queue: bool = True) -> float:
    """Rounds per second of the bare ring (the median over its processes)."""
    return ring_stats(n, rounds, use_queue)["rounds_per_s"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=400)
    ap.add_argument("--mailbox", action="store_true",
                    help="hand samples over as the consensus node does (one wakeup per round)")
    args = ap.parse_args()
    st = ring_stats(args.n, args.rounds, use_queue=not args.mailbox)
    print(f"bare Zenoh ring of {args.n} peer processes: {st['rounds_per_s']:.1f} rounds/s, "
          f"{st['cpu_us_per_round']:.0f} us CPU per round and process")


if __name__ == "__main__":
    main()
