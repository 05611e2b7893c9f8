"""The messaging floor of a broadcast step, without any control work.

    .venv/bin/python benchmarks/bench_zenoh_fanout.py [--n 100] [--steps 200]

One router process broadcasts a tick; n client processes (forked, one Zenoh session each) answer
with a 100-byte message; the router waits for all n answers before the next tick. This is the
communication pattern of ``deepteams run --mode broadcast`` with nothing else in it, so its
steps/s bounds what the full run can reach on this machine. The clients use the agents' Zenoh
runtime (common.bus.LEAN_RUNTIME; ``ZENOH_RUNTIME='()'``: zenoh's default). Printed beside
it, for the same n, the pure-Python floor of the same loop run in one process (queue hand-offs
only) as the baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import time

import zenoh

from deepteams.common.runtime.bus import free_endpoint, make_config, use_lean_runtime


def fanout(n: int, steps: int) -> float:
    endpoint = free_endpoint()
    r, w = os.pipe()
    router = os.fork()
    if router == 0:
        with zenoh.open(make_config("router", listen=[endpoint])) as s:
            q: queue.SimpleQueue = queue.SimpleQueue()
            s.declare_subscriber("bench/up/*", lambda smp: q.put(smp.payload.to_bytes()))
            pub = s.declare_publisher("bench/down")
            os.write(w, b"R")
            for _ in range(n):
                q.get()
            t0 = time.perf_counter()
            for _ in range(steps):
                pub.put(b"x" * 80)
                for _ in range(n):
                    q.get()
            os.write(w, json.dumps(steps / (time.perf_counter() - t0)).encode())
        os._exit(0)
    os.read(r, 1)
    kids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            use_lean_runtime()  # the agents' Zenoh runtime (ZENOH_RUNTIME="()": zenoh's default)
            with zenoh.open(make_config("client", connect=[endpoint])) as s:
                sub = s.declare_subscriber("bench/down")
                pub = s.declare_publisher(f"bench/up/{i}")
                time.sleep(0.5)
                pub.put(b"hello")
                for _ in range(steps):
                    sub.recv()
                    pub.put(b"y" * 100)
                time.sleep(0.2)
            os._exit(0)
        kids.append(pid)
    rate = float(os.read(r, 1000).decode())
    for pid in [*kids, router]:
        os.waitpid(pid, 0)
    return rate


def in_process(n: int, steps: int) -> float:
    q: queue.SimpleQueue = queue.SimpleQueue()
    t0 = time.perf_counter()
    for _ in range(steps):
        for _ in range(n):
            q.put(b"y" * 100)
        for _ in range(n):
            q.get()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    base = in_process(args.n, args.steps)
    rate = fanout(args.n, args.steps)
    print(f"n={args.n}: Zenoh fan-out/fan-in over {args.n} processes: {rate:.1f} steps/s; "
          f"same loop in one process: {base:.0f} steps/s (ratio {base / rate:.0f}x)")


if __name__ == "__main__":
    main()
