"""Per-level costs of a partial-sum hierarchy (groups -> host aggregators -> cloud), measured here.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_levels.py [--parts asbcde]
        [--hosts 4 16 32] [--json]

The figures behind docs/scale.md; each part prints its rows and a ratio against a baseline
measured in the same run (this machine is shared: compare within one run, not across runs).

(a) Zenoh on loopback, real sessions in forked processes (sessions opened after the fork, every
    one closed; multicast scouting off, explicit endpoints: ``make_config``): one router process,
    one publishing client, one subscribing client. For each message size (a few hundred bytes,
    a Deep or a host's partial, to 160 KB, a K = 5000 batch of d_x = d_u = 2 rows) the publisher
    puts a bounded number of messages (congestion control BLOCK, as the project's group
    publisher does) and the router's CPU time over the burst, less its idle CPU, divided by the
    messages is its forwarding cost per message; beside it the publisher's and subscriber's CPU
    per message, the throughput, and the ratio to the smallest size's router cost. Then the
    cost in the router process when it is the receiver (its own subscriber handing each payload
    to a queue that its main thread drains: what the cloud server or a host aggregator pays per
    message before decoding), and round-trip times: client -> router -> client (one hop each
    way) against client -> router -> client -> router -> client (two hops each way).
(s) = (a') one level's step: the router's own session broadcasts a 256-byte tick to C client
    processes (``--hosts``), each answers one message, the router waits for all C; its CPU per
    step and per answer, against (a)'s flood receive cost of the same size (the price of one
    message per sender per step, which Zenoh cannot batch).
(b) numpy, in this process: summing G partial aggregates of m * d_x floats (as decoded:
    tuples) for G up to 10^4, and checking a batch of K rows against its partial (the sum of
    c_i x_i' in agent order, compared bit for bit; and C' X by BLAS, compared to a tolerance),
    against copying the same rows (the memory floor).
(c) the wire codec (common/wire: ``Batch``, ``encode``, ``decode``, ``packed``): encoding and
    decoding a K-row batch for K in 100 .. 5000, against encoding and decoding the K single
    ``State`` messages it replaces.
(d) what a cloud can check of a host's partial without the rows: Ed25519 signatures (the
    ``cryptography`` package) and HMAC-SHA256 over a group's partial, per group.
(e) two levels end to end: a cloud router, 2 host aggregators (each a router for its groups
    and a client of the cloud), 3 group processes per host answering every Deep with a real
    K = 5000 Batch and an HMAC tag of its partial; the aggregators decode and check every
    batch, sum, and send one host partial with the tagged group partials; the cloud checks
    tags and sums. CPU per step of each level, against the model's sum of this run's unit
    costs from (a'), (b), (c) and (d).

(b), (c), (d) time this process's CPU (time.process_time), best of 7 rounds: on a shared
machine wall time also measures the neighbours. No assertion on durations: a figure, not a
test. Every loop is bounded, every wait has a timeout, and children left running at the end are
ended by their own pids.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: inherited by every child

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import queue  # noqa: E402
import statistics  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from deepteams.common.wire import Batch, Shapes, State, decode, encode, packed  # noqa: E402

SIZES = (256, 1024, 4096, 16_384, 65_000, 100_000, 160_000)
"""Payload bytes of (a): a Deep or a host partial (256 B, 1 KB), batches of K = 100 / 500 /
2000 / 3000 / 5000 rows of d_x = d_u = 2 (3.3, 16, 64, 96, 160 KB; Zenoh's batch is at most
65535 bytes, so the last two travel as fragments)."""
BUDGET_BYTES = 48 << 20  # per size: at most this many bytes ...
MAX_MSGS = 20_000  # ... and this many messages
MIN_MSGS = 300
PINGS = 300  # round trips per size in the latency test
WAIT_S = 60.0  # any single wait on a child
KEY = "bench/levels"


# ----------------------------------------------------------------------------- helpers
def _best_time(fn: Callable[[], object], *, min_s: float = 0.05, repeat: int = 7,
               max_calls: int = 100_000) -> float:
    """The best of ``repeat`` rounds of the CPU seconds per call of ``fn`` (this process's CPU
    time: on a shared machine wall time measures the neighbours too; the best round, timeit's
    rule, for what is left of them), each round at least ``min_s`` of CPU or ``max_calls``
    calls."""
    clock = time.process_time
    fn()  # warm
    calls = 1
    while calls < max_calls:
        t = clock()
        for _ in range(calls):
            fn()
        if clock() - t >= min_s:
            break
        calls *= 2
    rounds = []
    for _ in range(repeat):
        t = clock()
        for _ in range(calls):
            fn()
        rounds.append((clock() - t) / calls)
    return min(rounds)


def _child_env() -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"


def _matched(pub: Any) -> bool:
    """Whether a publisher knows of a matching subscriber (write-side filtering: before that its
    puts are not sent)."""
    return bool(pub.matching_status.matching)


def _recv(conn, what: str, timeout: float = WAIT_S):
    if not conn.poll(timeout):
        raise TimeoutError(f"no answer from the {what} within {timeout:g} s")
    return conn.recv()


# ----------------------------------------------------------------------------- (a) Zenoh
def _router_main(conn, endpoint: str) -> None:
    _child_env()
    import zenoh

    from deepteams.common.runtime.bus import make_config
    with zenoh.open(make_config("router", listen=[endpoint])) as s:
        local: queue.SimpleQueue = queue.SimpleQueue()
        s.declare_subscriber(f"{KEY}/local", lambda smp: local.put(smp.payload.to_bytes()))
        pong = s.declare_publisher(f"{KEY}/rpong", congestion_control=zenoh.CongestionControl.BLOCK)
        pings: queue.SimpleQueue = queue.SimpleQueue()
        s.declare_subscriber(f"{KEY}/rping", lambda smp: pings.put(smp.payload.to_bytes()))

        def echo() -> None:  # the router's own session answers pings (one hop each way)
            while (p := pings.get()) is not None:
                pong.put(p)

        echoer = threading.Thread(target=echo, daemon=True)
        echoer.start()
        conn.send("ready")
        while True:
            cmd = conn.recv()
            if cmd[0] == "mark":
                conn.send(time.process_time())
            elif cmd[0] == "local":  # drain n payloads from the local subscriber's queue
                n = cmd[1]
                conn.send("ready")
                got = nbytes = 0
                c0 = t0 = None
                deadline = time.monotonic() + WAIT_S
                while got < n and time.monotonic() < deadline:
                    try:
                        p = local.get(timeout=1.0)
                    except queue.Empty:
                        continue
                    if c0 is None:
                        c0, t0 = time.process_time(), time.perf_counter()
                    got += 1
                    nbytes += len(p)
                c1, t1 = time.process_time(), time.perf_counter()
                conn.send((got, nbytes, c1 - (c0 or c1), t1 - (t0 or t1)))
            else:
                break
        pings.put(None)
        echoer.join(5.0)
    conn.send("closed")


def _subscriber_main(conn, endpoint: str) -> None:
    _child_env()
    import zenoh

    from deepteams.common.runtime.bus import make_config, use_lean_runtime
    use_lean_runtime()  # the agents' runtime: one application worker thread
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        state = {"n": 0, "got": 0, "bytes": 0}
        done = threading.Event()

        def on_data(smp) -> None:
            state["got"] += 1
            state["bytes"] += len(smp.payload)
            if state["got"] >= state["n"]:
                done.set()

        s.declare_subscriber(f"{KEY}/data", on_data)
        pong = s.declare_publisher(f"{KEY}/pong", congestion_control=zenoh.CongestionControl.BLOCK)
        pings = s.declare_subscriber(f"{KEY}/ping")
        conn.send("ready")
        while True:
            cmd = conn.recv()
            if cmd[0] == "expect":
                state.update(n=cmd[1], got=0, bytes=0)
                done.clear()
                c0 = time.process_time()
                conn.send("ready")
                done.wait(WAIT_S)
                conn.send((state["got"], state["bytes"], time.process_time() - c0))
            elif cmd[0] == "echo":
                conn.send("ready")
                for _ in range(cmd[1]):
                    smp = pings.recv()
                    pong.put(smp.payload.to_bytes())
                conn.send("echoed")
            else:
                break
    conn.send("closed")


def _publisher_main(conn, endpoint: str) -> None:
    _child_env()
    import zenoh

    from deepteams.common.runtime.bus import make_config, use_lean_runtime
    use_lean_runtime()
    block = zenoh.CongestionControl.BLOCK
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        pubs = {k: s.declare_publisher(f"{KEY}/{k}", congestion_control=block)
                for k in ("data", "local", "ping", "rping")}
        pongs = {"ping": s.declare_subscriber(f"{KEY}/pong"), "rping": s.declare_subscriber(f"{KEY}/rpong")}
        conn.send("ready")
        while True:
            cmd = conn.recv()
            if cmd[0] == "matched":  # write-side filtering: wait until each key has a subscriber
                deadline = time.monotonic() + WAIT_S
                while time.monotonic() < deadline and not all(map(_matched, pubs.values())):
                    time.sleep(0.05)
                conn.send(all(map(_matched, pubs.values())))
            elif cmd[0] == "send":  # ("send", key, size, n)
                _, key, size, n = cmd
                payload = os.urandom(size)
                pub = pubs[key]
                c0, t0 = time.process_time(), time.perf_counter()
                for _ in range(n):
                    pub.put(payload)
                conn.send((time.process_time() - c0, time.perf_counter() - t0))
            elif cmd[0] == "ping":  # ("ping", key, size, n): round trips, in seconds
                _, key, size, n = cmd
                payload = os.urandom(size)
                pub, sub = pubs[key], pongs[key]
                rtts = []
                for _ in range(n):
                    t0 = time.perf_counter()
                    pub.put(payload)
                    sub.recv()
                    rtts.append(time.perf_counter() - t0)
                conn.send(rtts)
            else:
                break
    conn.send("closed")


def _n_for(size: int) -> int:
    return max(MIN_MSGS, min(MAX_MSGS, BUDGET_BYTES // size))


def part_a(sizes: tuple[int, ...] = SIZES) -> dict:
    from deepteams.common.runtime.bus import free_endpoint
    ctx = mp.get_context("fork")
    endpoint = free_endpoint()
    pipes = {name: ctx.Pipe() for name in ("router", "sub", "pub")}
    targets = {"router": _router_main, "sub": _subscriber_main, "pub": _publisher_main}
    procs = {}
    out: dict = {"forward": [], "receive": [], "rtt": []}
    try:
        procs["router"] = ctx.Process(target=_router_main, args=(pipes["router"][1], endpoint))
        procs["router"].start()
        R = pipes["router"][0]
        _recv(R, "router")
        for name in ("sub", "pub"):
            procs[name] = ctx.Process(target=targets[name], args=(pipes[name][1], endpoint))
            procs[name].start()
        S, P = pipes["sub"][0], pipes["pub"][0]
        _recv(S, "subscriber")
        _recv(P, "publisher")
        P.send(("matched",))
        if not _recv(P, "publisher"):
            raise RuntimeError("the publisher's keys found no subscriber")

        def mark() -> float:
            R.send(("mark",))
            return _recv(R, "router")

        # the router's idle CPU (keep-alives, timers): subtracted from each burst
        r0, t0 = mark(), time.perf_counter()
        time.sleep(1.0)
        idle = (mark() - r0) / (time.perf_counter() - t0)
        out["router_idle_cpu_share"] = idle

        def burst(size: int, n: int) -> dict:
            S.send(("expect", n))
            _recv(S, "subscriber")
            r0, w0 = mark(), time.perf_counter()
            P.send(("send", "data", size, n))
            p_cpu, p_wall = _recv(P, "publisher")
            got, nbytes, s_cpu = _recv(S, "subscriber", WAIT_S + 5)
            wall = time.perf_counter() - w0
            r_cpu = mark() - r0 - idle * wall
            return {"size": size, "n": n, "received": got, "router_us": 1e6 * r_cpu / n,
                    "pub_us": 1e6 * p_cpu / n, "sub_us": 1e6 * s_cpu / n,
                    "msgs_per_s": got / wall, "mb_per_s": nbytes / wall / 1e6}

        burst(1024, 2000)  # warm-up, not reported
        for size in sizes:
            out["forward"].append(burst(size, _n_for(size)))
        base = out["forward"][0]["router_us"]
        for row in out["forward"]:
            row["ratio_to_smallest"] = row["router_us"] / base if base > 0 else float("nan")

        # the router process as the receiver (the cloud server / a host aggregator)
        for size in sizes:
            n = _n_for(size)
            R.send(("local", n))
            _recv(R, "router")
            P.send(("send", "local", size, n))
            _recv(P, "publisher")
            got, nbytes, cpu, wall = _recv(R, "router", WAIT_S + 5)
            out["receive"].append({"size": size, "n": n, "received": got,
                                   "cpu_us": 1e6 * cpu / max(got, 1),
                                   "msgs_per_s": got / wall if wall > 0 else float("nan")})

        # round trips: one hop each way (the router answers) and two (a client behind it answers)
        for size in (256, 16_384, 100_000):
            P.send(("ping", "rping", size, PINGS))
            direct = _recv(P, "publisher")
            S.send(("echo", PINGS))
            _recv(S, "subscriber")
            P.send(("ping", "ping", size, PINGS))
            via = _recv(P, "publisher")
            _recv(S, "subscriber")
            q = lambda v, p: 1e6 * float(np.quantile(v, p))  # noqa: E731
            out["rtt"].append({"size": size, "one_hop_median_us": q(direct, 0.5),
                               "one_hop_p99_us": q(direct, 0.99), "two_hop_median_us": q(via, 0.5),
                               "two_hop_p99_us": q(via, 0.99)})
    finally:
        for name in ("pub", "sub", "router"):
            if name in procs:
                end, _ = pipes[name]
                try:
                    end.send(("quit",))
                    _recv(end, name, 20.0)
                except (OSError, TimeoutError, EOFError):
                    pass
        for p in procs.values():
            p.join(20.0)
            if p.is_alive():
                p.kill()  # by its own pid: a child of this benchmark
                p.join(5.0)
    return out


def _step_router_main(conn, endpoint: str, hosts: int) -> None:
    _child_env()
    import zenoh

    from deepteams.common.runtime.bus import make_config
    with zenoh.open(make_config("router", listen=[endpoint])) as s:
        ups: queue.SimpleQueue = queue.SimpleQueue()
        s.declare_subscriber(f"{KEY}/up/*", lambda smp: ups.put(smp.payload.to_bytes()))
        down = s.declare_publisher(f"{KEY}/down", congestion_control=zenoh.CongestionControl.BLOCK)
        conn.send("ready")
        tick = os.urandom(256)  # a Deep: a few hundred bytes
        while True:
            cmd = conn.recv()
            if cmd[0] != "run":
                break
            steps = cmd[1]
            walls = []
            c0 = time.process_time()
            ok = True
            for _ in range(steps):
                t0 = time.perf_counter()
                down.put(tick)
                try:
                    for _ in range(hosts):
                        ups.get(timeout=WAIT_S)
                except queue.Empty:
                    ok = False
                    break
                walls.append(time.perf_counter() - t0)
            conn.send((ok, time.process_time() - c0, walls))
    conn.send("closed")


def _step_client_main(conn, endpoint: str, i: int) -> None:
    _child_env()
    import zenoh

    from deepteams.common.runtime.bus import make_config, use_lean_runtime
    use_lean_runtime()
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        sub = s.declare_subscriber(f"{KEY}/down")
        pub = s.declare_publisher(f"{KEY}/up/{i}", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + WAIT_S
        while not _matched(pub) and time.monotonic() < deadline:
            time.sleep(0.05)
        conn.send("ready")
        while True:
            cmd = conn.recv()
            if cmd[0] != "run":
                break
            _, size, steps = cmd
            payload = os.urandom(size)
            c0 = time.process_time()
            conn.send("armed")
            for _ in range(steps):
                if sub.recv() is None:
                    break
                pub.put(payload)
            conn.send(time.process_time() - c0)
    conn.send("closed")


def part_a_steps(hosts: int = 8, sizes: tuple[int, ...] = (256, 16_384, 160_000)) -> dict:
    """One level's step: the router's own session broadcasts a 256-byte tick, ``hosts`` client
    processes each answer with one message of ``size`` bytes, the router waits for all of them:
    messages one at a time per sender, as a level sees them (no flood for Zenoh to batch)."""
    from deepteams.common.runtime.bus import free_endpoint
    ctx = mp.get_context("fork")
    endpoint = free_endpoint()
    rpipe = ctx.Pipe()
    router = ctx.Process(target=_step_router_main, args=(rpipe[1], endpoint, hosts))
    clients, cpipes = [], []
    out: dict = {"hosts": hosts, "rows": []}
    try:
        router.start()
        R = rpipe[0]
        _recv(R, "router")
        for i in range(hosts):
            cp = ctx.Pipe()
            c = ctx.Process(target=_step_client_main, args=(cp[1], endpoint, i))
            c.start()
            clients.append(c)
            cpipes.append(cp[0])
        for end in cpipes:
            _recv(end, "client")
        time.sleep(0.5)  # the router's tick publisher learns of every subscriber

        def run(size: int, steps: int) -> tuple:
            for cp in cpipes:
                cp.send(("run", size, steps))
            for cp in cpipes:
                _recv(cp, "client")
            R.send(("run", steps))
            ok, cpu, walls = _recv(R, "router", WAIT_S * 2)
            c_cpu = [_recv(cp, "client", WAIT_S * 2) for cp in cpipes]
            return ok, cpu, walls, c_cpu

        run(256, 20)  # warm-up
        for size in sizes:
            steps = 400 if size <= 4096 else 150
            ok, cpu, walls, c_cpu = run(size, steps)
            w = np.array(walls) if walls else np.array([float("nan")])
            out["rows"].append({"size": size, "steps": steps, "ok": ok,
                                "router_cpu_us_per_step": 1e6 * cpu / steps,
                                "router_cpu_us_per_answer": 1e6 * cpu / (steps * hosts),
                                "client_cpu_us_per_step": 1e6 * statistics.fmean(c_cpu) / steps,
                                "step_median_us": 1e6 * float(np.median(w)),
                                "step_p99_us": 1e6 * float(np.quantile(w, 0.99)),
                                "steps_per_s": len(walls) / float(w.sum()) if walls else float("nan")})
    finally:
        for end in [*cpipes, rpipe[0]]:
            try:
                end.send(("quit",))
                _recv(end, "child", 20.0)
            except (OSError, TimeoutError, EOFError):
                pass
        for p in [*clients, router]:
            p.join(20.0)
            if p.is_alive():
                p.kill()  # by its own pid: a child of this benchmark
                p.join(5.0)
    return out


def print_a_steps(res: dict) -> None:
    print(f"(a') one level's step over Zenoh: the router broadcasts a 256 B tick to {res['hosts']} client "
          f"processes, each answers one message, the router waits for all {res['hosts']}")
    print("    size B  steps  router CPU us/step  us/answer  client CPU us/step  step median us  "
          "p99 us  steps/s")
    for r in res["rows"]:
        print(f"    {r['size']:>6} {r['steps']:>6} {r['router_cpu_us_per_step']:>19.0f} "
              f"{r['router_cpu_us_per_answer']:>10.1f} {r['client_cpu_us_per_step']:>19.0f} "
              f"{r['step_median_us']:>15.0f} {r['step_p99_us']:>7.0f} {r['steps_per_s']:>8.0f}"
              f"{'' if r['ok'] else '  (timed out)'}")


def print_a(res: dict) -> None:
    print("(a) Zenoh router on loopback: CPU per message forwarded client -> router -> client "
          f"(router idle CPU {100 * res['router_idle_cpu_share']:.1f} % of a core, subtracted)")
    print("    size B    msgs  recvd  router us/msg  x smallest  pub us/msg  sub us/msg    msgs/s     MB/s")
    for r in res["forward"]:
        print(f"    {r['size']:>6} {r['n']:>7} {r['received']:>6} {r['router_us']:>14.2f} "
              f"{r['ratio_to_smallest']:>11.2f} {r['pub_us']:>11.2f} {r['sub_us']:>11.2f} "
              f"{r['msgs_per_s']:>9.0f} {r['mb_per_s']:>8.1f}")
    print("    the router process as the receiver (its own subscriber -> queue -> main thread):")
    print("    size B    msgs  recvd  process CPU us/msg    msgs/s")
    for r in res["receive"]:
        print(f"    {r['size']:>6} {r['n']:>7} {r['received']:>6} {r['cpu_us']:>19.2f} "
              f"{r['msgs_per_s']:>9.0f}")
    print("    round trips (us): one hop each way (router answers) vs two hops (a client behind it)")
    for r in res["rtt"]:
        print(f"    {r['size']:>6} B: one hop median {r['one_hop_median_us']:.0f}, p99 "
              f"{r['one_hop_p99_us']:.0f}; two hops median {r['two_hop_median_us']:.0f}, p99 "
              f"{r['two_hop_p99_us']:.0f} (ratio of medians "
              f"{r['two_hop_median_us'] / r['one_hop_median_us']:.2f})")


# ----------------------------------------------------------------------------- (b) numpy
def _sum_row(rng: np.random.Generator, m: int, d_x: int, G: int) -> dict:
    w = m * d_x
    parts = [tuple(rng.standard_normal(w).tolist()) for _ in range(G)]  # as decoded
    stack = np.array(parts)
    t_from_tuples = _best_time(lambda: np.array(parts).sum(axis=0))
    t_stacked = _best_time(lambda: stack.sum(axis=0))
    t_copy = _best_time(lambda: stack.copy())
    acc = np.zeros(w)
    for p in stack:  # group after group: the order a level sums in
        acc = acc + p
    return {"m": m, "d_x": d_x, "G": G, "from_tuples_us": 1e6 * t_from_tuples,
            "stacked_us": 1e6 * t_stacked, "copy_us": 1e6 * t_copy,
            "per_partial_us": 1e6 * t_from_tuples / G,
            "in_order": bool(np.array_equal(acc, stack.sum(axis=0)))}


def _check_row(rng: np.random.Generator, m: int, d_x: int, K: int) -> dict:
    C = rng.standard_normal((K, m))
    X = rng.standard_normal((K, d_x))
    partial = (C[:, :, None] * X[:, None, :]).sum(axis=0)  # in agent order
    t_exact = _best_time(lambda: np.array_equal((C[:, :, None] * X[:, None, :]).sum(axis=0), partial))
    t_blas = _best_time(lambda: np.allclose(C.T @ X, partial, rtol=1e-12, atol=1e-12))
    t_copy = _best_time(lambda: X.copy())
    return {"m": m, "d_x": d_x, "K": K, "exact_us": 1e6 * t_exact, "blas_us": 1e6 * t_blas,
            "copy_us": 1e6 * t_copy, "exact_per_row_ns": 1e9 * t_exact / K}


def part_b() -> dict:
    rng = np.random.default_rng(0)
    out: dict = {"sum": [], "check": []}
    for m, d_x in ((1, 2), (4, 10)):
        out["sum"] += [_sum_row(rng, m, d_x, G) for G in (10, 100, 1000, 10_000)]
        out["check"] += [_check_row(rng, m, d_x, K) for K in (100, 500, 1000, 5000)]
    return out


def print_b(res: dict) -> None:
    print("(b) numpy: summing G partials of m*d_x floats (decoded tuples -> array -> sum over groups)")
    print("    m d_x      G  from tuples us  per partial us  stacked sum us  copy us  in order")
    for r in res["sum"]:
        print(f"    {r['m']} {r['d_x']:>3} {r['G']:>6} {r['from_tuples_us']:>15.1f} "
              f"{r['per_partial_us']:>15.3f} {r['stacked_us']:>15.1f} {r['copy_us']:>8.1f}  {r['in_order']}")
    print("    checking a batch of K rows against its partial (sum of c_i x_i' in agent order, bit for "
          "bit; C'X by BLAS to 1e-12), against copying the K rows")
    print("    m d_x     K  exact us  ns/row  BLAS us  copy us  exact / copy")
    for r in res["check"]:
        print(f"    {r['m']} {r['d_x']:>3} {r['K']:>5} {r['exact_us']:>9.1f} {r['exact_per_row_ns']:>7.1f} "
              f"{r['blas_us']:>8.1f} {r['copy_us']:>8.2f} {r['exact_us'] / r['copy_us']:>13.0f}")


# ----------------------------------------------------------------------------- (c) codec
def _codec_row(rng: np.random.Generator, shapes: Shapes, K: int) -> dict:
    d_x, d_u, m = shapes.d_x, shapes.d_u, shapes.m
    x = rng.standard_normal((K, d_x))
    u = rng.standard_normal((K, d_u))
    partial = tuple(rng.standard_normal(m * d_x).tolist())
    batch = Batch(sender=1000, step=7, seq=8, stamp_ns=time.time_ns(), count=K, x=x, u_prev=u,
                  partial=partial, slack=0.0, solve_ns=12345)
    payload = encode(batch)

    def dec() -> tuple:
        msg = decode(payload, shapes, expect=Batch, sender=1000)
        return packed(msg.x, K, d_x, "x"), packed(msg.u_prev, K, d_u, "u_prev")

    xs, us = dec()
    if not (np.array_equal(xs, x) and np.array_equal(us, u)):
        raise RuntimeError("a batch did not decode to its rows")
    t_enc = _best_time(lambda: encode(batch))
    t_dec = _best_time(dec)
    # the baseline: the K single States a batch replaces (x, contribution, u_prev each)
    states = [State(sender=1000 + i, step=7, seq=8, stamp_ns=1, x=tuple(x[i].tolist()),
                    contrib=tuple(np.outer(np.ones(m), x[i]).reshape(-1).tolist()),
                    u_prev=tuple(u[i].tolist()), slack=0.0, solve_ns=1) for i in range(K)]
    s_payloads = [encode(st) for st in states]
    reps = 3 if K >= 1000 else 5
    t_s_enc = _best_time(lambda: [encode(st) for st in states], min_s=0.0, repeat=reps)
    t_s_dec = _best_time(
        lambda: [decode(p, shapes, expect=State, sender=1000 + i) for i, p in enumerate(s_payloads)],
        min_s=0.0, repeat=reps)
    return {"K": K, "bytes": len(payload), "encode_us": 1e6 * t_enc, "decode_us": 1e6 * t_dec,
            "per_row_ns": 1e9 * (t_enc + t_dec) / K, "states_bytes": sum(map(len, s_payloads)),
            "states_encode_us": 1e6 * t_s_enc, "states_decode_us": 1e6 * t_s_dec,
            "ratio": (t_s_enc + t_s_dec) / (t_enc + t_dec)}


def part_c(d_x: int = 2, d_u: int = 2, m: int = 1) -> dict:
    rng = np.random.default_rng(1)
    shapes = Shapes(d_x, d_u, m)
    return {"d_x": d_x, "d_u": d_u, "m": m,
            "rows": [_codec_row(rng, shapes, K) for K in (100, 500, 1000, 2000, 5000)]}


def print_c(res: dict) -> None:
    print(f"(c) the wire codec: a K-row Batch (d_x = {res['d_x']}, d_u = {res['d_u']}, m = {res['m']}) "
          "encoded, and decoded with packed() of x and u_prev, against the K States it replaces")
    print("        K    bytes  encode us  decode us  ns/row  K States: bytes  encode us  decode us  "
          "States / Batch")
    for r in res["rows"]:
        print(f"    {r['K']:>5} {r['bytes']:>8} {r['encode_us']:>10.1f} {r['decode_us']:>10.1f} "
              f"{r['per_row_ns']:>7.1f} {r['states_bytes']:>16} {r['states_encode_us']:>10.0f} "
              f"{r['states_decode_us']:>10.0f} {r['ratio']:>15.0f}")


# ----------------------------------------------------------------------------- (d) checks
def part_d(m: int = 1, d_x: int = 2) -> dict:
    import hashlib
    import hmac

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    rng = np.random.default_rng(2)
    msg = np.ascontiguousarray(rng.standard_normal(m * d_x)).tobytes() + b"\x00" * 24  # + ids, step
    key = Ed25519PrivateKey.generate()
    pub = key.public_key()
    sig = key.sign(msg)
    secret = os.urandom(32)
    tag = hmac.new(secret, msg, hashlib.sha256).digest()
    t_sign = _best_time(lambda: key.sign(msg))
    t_verify = _best_time(lambda: pub.verify(sig, msg))
    t_hmac = _best_time(lambda: hmac.compare_digest(hmac.new(secret, msg, hashlib.sha256).digest(), tag))
    t_add = _best_time(lambda: np.frombuffer(msg, dtype="<f8", count=m * d_x).sum())  # a baseline
    return {"bytes": len(msg), "ed25519_sign_us": 1e6 * t_sign, "ed25519_verify_us": 1e6 * t_verify,
            "hmac_sha256_us": 1e6 * t_hmac, "frombuffer_sum_us": 1e6 * t_add}


def print_d(res: dict) -> None:
    print(f"(d) per group partial ({res['bytes']} B signed): Ed25519 sign {res['ed25519_sign_us']:.1f} us, "
          f"verify {res['ed25519_verify_us']:.1f} us; HMAC-SHA256 {res['hmac_sha256_us']:.2f} us; "
          f"baseline (read its floats and add them) {res['frombuffer_sum_us']:.2f} us "
          f"(verify / baseline {res['ed25519_verify_us'] / res['frombuffer_sum_us']:.0f}x)")


# ----------------------------------------------------------------------------- (e) two levels
def _group_rows(gid: int, K: int, m: int, d_x: int, d_u: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A group's loadings C (K, m), states (K, d_x) and actions (K, d_u): the same on every side
    (a stand-in for the registration the aggregator would hold)."""
    rng = np.random.default_rng(1000 + gid)
    return rng.random((K, m)), rng.standard_normal((K, d_x)), rng.standard_normal((K, d_u))


def _tag_key(gid: int) -> bytes:  # the key a group shares with the cloud only (a stand-in)
    return gid.to_bytes(4, "little") * 8


def _e_group_main(conn, endpoint: str, gid: int, K: int, shapes: Shapes) -> None:
    _child_env()
    import hashlib
    import hmac

    import zenoh

    from deepteams.common.runtime.bus import make_config, use_lean_runtime
    use_lean_runtime()
    C, X, U = _group_rows(gid, K, shapes.m, shapes.d_x, shapes.d_u)
    partial = (C[:, :, None] * X[:, None, :]).sum(axis=0)  # in agent order
    pbytes = np.ascontiguousarray(partial, dtype="<f8").tobytes()
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        sub = s.declare_subscriber(f"{KEY}/host/down")
        pub = s.declare_publisher(f"{KEY}/host/up/{gid}", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + WAIT_S
        while not _matched(pub) and time.monotonic() < deadline:
            time.sleep(0.05)
        conn.send("ready")
        steps = conn.recv()
        c0 = time.process_time()
        for _ in range(steps):
            smp = sub.recv()
            if smp is None:
                break
            step = int.from_bytes(smp.payload.to_bytes()[:8], "little")
            tag = hmac.new(_tag_key(gid), step.to_bytes(8, "little") + pbytes, hashlib.sha256).digest()
            pub.put(encode(Batch(sender=gid * K, step=step, seq=step, stamp_ns=time.time_ns(), count=K,
                                 x=X, u_prev=U, partial=tuple(partial.reshape(-1).tolist()),
                                 slack=0.0, solve_ns=0)), attachment=tag)
        conn.send(time.process_time() - c0)
    conn.send("closed")


def _e_host_main(conn, cloud: str, own: str, h: int, gids: list[int], K: int, shapes: Shapes) -> None:
    """A host aggregator: a router for its groups, a client of the cloud."""
    _child_env()
    import msgpack
    import zenoh

    from deepteams.common.runtime.bus import make_config
    m, d_x = shapes.m, shapes.d_x
    loads = {g: _group_rows(g, K, m, d_x, shapes.d_u)[0] for g in gids}
    with zenoh.open(make_config("router", listen=[own])) as local, \
            zenoh.open(make_config("client", connect=[cloud])) as up:
        batches: queue.SimpleQueue = queue.SimpleQueue()
        local.declare_subscriber(f"{KEY}/host/up/*", lambda smp: batches.put(
            (smp.payload.to_bytes(), smp.attachment.to_bytes() if smp.attachment else b"")))
        down = local.declare_publisher(f"{KEY}/host/down", congestion_control=zenoh.CongestionControl.BLOCK)
        deeps = up.declare_subscriber(f"{KEY}/cloud/down")
        partial_pub = up.declare_publisher(f"{KEY}/cloud/up/{h}",
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + WAIT_S
        while not _matched(partial_pub) and time.monotonic() < deadline:
            time.sleep(0.05)
        conn.send("ready")
        steps = conn.recv()
        conn.send("go")
        by_sender = {g * K: g for g in gids}
        refused = 0
        c0 = time.process_time()
        for _ in range(steps):
            deep = deeps.recv()
            if deep is None:
                break
            payload = deep.payload.to_bytes()
            step = int.from_bytes(payload[:8], "little")
            down.put(payload)
            total = np.zeros((m, d_x))
            parts = {}
            for _ in range(len(gids)):
                raw, tag = batches.get(timeout=WAIT_S)
                msg = decode(raw, shapes, expect=Batch)
                g = by_sender[msg.sender]
                X = packed(msg.x, K, d_x, "x")
                partial = np.array(msg.partial).reshape(m, d_x)
                C = loads[g]
                if msg.step != step or not np.array_equal((C[:, :, None] * X[:, None, :]).sum(axis=0),
                                                          partial):
                    refused += 1
                    continue
                parts[g] = (np.ascontiguousarray(partial, dtype="<f8").tobytes(), tag)
            for g in sorted(parts):  # in group order
                total = total + np.frombuffer(parts[g][0], dtype="<f8").reshape(m, d_x)
            partial_pub.put(msgpack.packb([step, np.ascontiguousarray(total).tobytes(),
                                           [[g, *parts[g]] for g in sorted(parts)]], use_bin_type=True))
        conn.send((time.process_time() - c0, refused))
    conn.send("closed")


def _e_cloud_main(conn, endpoint: str, hosts: int, group_ids: list[int], shapes: Shapes) -> None:
    _child_env()
    import hashlib
    import hmac

    import msgpack
    import zenoh

    from deepteams.common.runtime.bus import make_config
    m, d_x = shapes.m, shapes.d_x
    with zenoh.open(make_config("router", listen=[endpoint])) as s:
        ups: queue.SimpleQueue = queue.SimpleQueue()
        s.declare_subscriber(f"{KEY}/cloud/up/*", lambda smp: ups.put(smp.payload.to_bytes()))
        down = s.declare_publisher(f"{KEY}/cloud/down", congestion_control=zenoh.CongestionControl.BLOCK)
        conn.send("ready")
        steps = conn.recv()
        walls, bad = [], 0
        c0 = time.process_time()
        for step in range(steps):
            t0 = time.perf_counter()
            down.put(step.to_bytes(8, "little") + os.urandom(70))  # a Deep's size
            X = np.zeros((m, d_x))
            for _ in range(hosts):
                raw = ups.get(timeout=WAIT_S)
                st, total, parts = msgpack.unpackb(raw, raw=False, max_bin_len=1 << 20)
                acc = np.zeros((m, d_x))
                for g, pbytes, tag in parts:  # each group's tag, then the host's sum re-added
                    want = hmac.new(_tag_key(g), st.to_bytes(8, "little") + pbytes, hashlib.sha256).digest()
                    if st != step or not hmac.compare_digest(want, tag):
                        bad += 1
                    acc = acc + np.frombuffer(pbytes, dtype="<f8").reshape(m, d_x)
                if not np.array_equal(acc, np.frombuffer(total, dtype="<f8").reshape(m, d_x)):
                    bad += 1
                X = X + acc
            walls.append(time.perf_counter() - t0)
        conn.send((time.process_time() - c0, walls, bad))
    conn.send("closed")


def part_e(hosts: int = 2, groups: int = 3, K: int = 5000, steps: int = 100) -> dict:
    """Two levels end to end on loopback: a cloud router, ``hosts`` aggregators (each a router
    for its ``groups`` group processes and a client of the cloud) and their groups, each group
    answering every Deep with a real K-row Batch (and an HMAC tag of its partial); each
    aggregator decodes, checks every batch against its partial, sums, and sends one host
    partial with the groups' tagged partials; the cloud checks the tags and the sums."""
    from deepteams.common.runtime.bus import free_endpoints
    shapes = Shapes(2, 2, 1)
    ctx = mp.get_context("fork")
    cloud_ep, *host_eps = free_endpoints(1 + hosts)
    procs: list = []
    ends: list = []

    def start(target, *args) -> Any:
        a, b = ctx.Pipe()
        p = ctx.Process(target=target, args=(b, *args))
        p.start()
        procs.append(p)
        ends.append(a)
        return a

    out: dict = {"hosts": hosts, "groups_per_host": groups, "K": K, "steps": steps}
    try:
        gids_of = {h: list(range(h * groups, (h + 1) * groups)) for h in range(hosts)}
        cloud = start(_e_cloud_main, cloud_ep, hosts, [g for v in gids_of.values() for g in v], shapes)
        _recv(cloud, "cloud")
        hs = [start(_e_host_main, cloud_ep, host_eps[h], h, gids_of[h], K, shapes) for h in range(hosts)]
        for c in hs:
            _recv(c, "host aggregator")
        gs = [start(_e_group_main, host_eps[h], g, K, shapes) for h in range(hosts) for g in gids_of[h]]
        for c in gs:
            _recv(c, "group")
        time.sleep(0.5)  # every tick publisher learns of its subscribers
        for c in [*gs, *hs]:
            c.send(steps)
        for c in hs:
            _recv(c, "host aggregator")
        cloud.send(steps)
        c_cpu, walls, bad = _recv(cloud, "cloud", WAIT_S * 4)
        h_res = [_recv(c, "host aggregator", WAIT_S) for c in hs]
        g_cpu = [_recv(c, "group", WAIT_S) for c in gs]
        w = np.array(walls)
        out.update(cloud_cpu_us_per_step=1e6 * c_cpu / steps,
                   host_cpu_us_per_step=[1e6 * cpu / steps for cpu, _ in h_res],
                   refused=sum(r for _, r in h_res), bad_at_cloud=bad,
                   group_cpu_us_per_step=1e6 * statistics.fmean(g_cpu) / steps,
                   step_median_us=1e6 * float(np.median(w)), step_p99_us=1e6 * float(np.quantile(w, 0.99)))
    finally:
        for c in ends:
            try:
                _recv(c, "child", 20.0)  # its "closed"
            except (OSError, TimeoutError, EOFError):
                pass
        for p in procs:
            p.join(20.0)
            if p.is_alive():
                p.kill()  # by its own pid: a child of this benchmark
                p.join(5.0)
    return out


def print_e(res: dict, model: dict | None) -> None:
    print(f"(e) two levels on loopback: a cloud, {res['hosts']} host aggregators, {res['groups_per_host']} "
          f"groups of K = {res['K']} each (160 KB batches), {res['steps']} steps; refused batches "
          f"{res['refused']}, bad host partials {res['bad_at_cloud']}")
    hosts = ", ".join(f"{v:.0f}" for v in res["host_cpu_us_per_step"])
    print(f"    CPU per step: cloud {res['cloud_cpu_us_per_step']:.0f} us, each host aggregator {hosts} us, "
          f"each group {res['group_cpu_us_per_step']:.0f} us (no control work); step median "
          f"{res['step_median_us']:.0f} us, p99 {res['step_p99_us']:.0f} us")
    if model:
        mean_host = statistics.fmean(res["host_cpu_us_per_step"])
        print(f"    the model from this run's unit costs: host aggregator {model['host_us']:.0f} us "
              f"(measured / model {mean_host / model['host_us']:.2f}), cloud {model['cloud_us']:.0f} us "
              f"(measured / model {res['cloud_cpu_us_per_step'] / model['cloud_us']:.2f})")


def e_model(res: dict, hosts: int, groups: int) -> dict | None:
    """The per-step CPU of (e)'s levels from the unit costs of (a), (a'), (b), (c), (d) of this
    run: a host takes G batches (a' answer of 160 KB, decode, check, add) and one Deep (a'
    answer of 256 B) and puts one partial of ~1 KB ((a)'s put); the cloud takes H host partials
    (a' answer of 256 B) with G tags and G additions each."""
    try:
        s4 = next(r for r in res["s"] if r["hosts"] == min(x["hosts"] for x in res["s"]))
        answer = {row["size"]: row["router_cpu_us_per_answer"] for row in s4["rows"]}
        put = next(r["pub_us"] for r in res["a"]["forward"] if r["size"] == 1024)
        check = next(r["exact_us"] for r in res["b"]["check"] if (r["m"], r["d_x"], r["K"]) == (1, 2, 5000))
        dec = next(r["decode_us"] for r in res["c"]["rows"] if r["K"] == 5000)
        add = next(r["per_partial_us"] for r in res["b"]["sum"] if (r["m"], r["d_x"], r["G"]) == (1, 2, 10))
        tag = res["d"]["hmac_sha256_us"]
    except (KeyError, StopIteration):
        return None
    return {"host_us": groups * (answer[160_000] + dec + check + add) + answer[256] + put,
            "cloud_us": hosts * (answer[256] + groups * (tag + add))}


def _print_steps(runs: list[dict]) -> None:
    for r in runs:
        print_a_steps(r)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="asbcde", help="which parts to run (default asbcde; s: (a')")
    ap.add_argument("--hosts", type=int, nargs="+", default=[4, 16, 32],
                    help="client processes of (a'), one run each (default 4 16 32)")
    ap.add_argument("--json", action="store_true", help="also print every figure as one JSON object")
    args = ap.parse_args()
    res: dict = {"cpus": os.cpu_count()}
    hosts = tuple(args.hosts)
    for part, run, show in (("a", part_a, print_a),
                            ("s", lambda: [part_a_steps(h) for h in hosts], _print_steps),
                            ("b", part_b, print_b), ("c", part_c, print_c), ("d", part_d, print_d)):
        if part in args.parts:
            t = time.perf_counter()
            res[part] = run()
            show(res[part])
            print(f"    ({part}: {time.perf_counter() - t:.1f} s)", flush=True)
    if "a" in res and "s" in res:  # the price of one message per sender per step (no batching)
        flood = {r["size"]: r["cpu_us"] for r in res["a"]["receive"]}
        for r in res["s"]:
            ratios = ", ".join(f"{row['size']} B {row['router_cpu_us_per_answer'] / flood[row['size']]:.0f}x"
                               for row in r["rows"] if flood.get(row["size"]))
            print(f"(a'/a) {r['hosts']} clients: CPU per answer in steps / per message in a flood: {ratios}")
    if "e" in args.parts:
        t = time.perf_counter()
        res["e"] = part_e(hosts=2, groups=3)
        res["e_model"] = e_model(res, 2, 3)
        print_e(res["e"], res["e_model"])
        print(f"    (e: {time.perf_counter() - t:.1f} s)", flush=True)
    if args.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
