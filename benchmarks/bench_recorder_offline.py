"""The recorder's own CPU per message, without Zenoh: a run's stream fed to it in one process.

    .venv/bin/python benchmarks/bench_recorder_offline.py [--n 100] [--steps 300] [--repeat 3]
                                                          [--per-process K] [--profile FILE]

Builds the messages of a broadcast run of the scenario (genuine payloads: each agent's Register,
then per step one Deep and n States, then every Report; the values of ``deepteams solve``), then
hands them to a recorder (``open_recording``, every channel, derived ones included) the way its
loop does (``loop._handle_burst``: bursts of what queued meanwhile), and prints the process CPU
time per message of the whole recording, ``finish()`` included, and the file's size. The writer
closes a chunk as often as it would live (every ``FLUSH_INTERVAL_S`` at ``--rate`` steps/s). What
Zenoh costs on top (its callback, the hand-off to the recording thread) is what
``bench_recorder_floor.py``'s bare recorder measures. ``--per-process K``: the stream of a batched run
(``--agents-per-process K``): each group's BatchRegister, then per step one Deep and one Batch per
group, then every group's Report; it prints the CPU per agent row too (per message means little
when a message holds K rows). ``--profile FILE``: cProfile statistics of the last repeat. Figures
only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from deepteams.broker.recording import loop as rloop  # noqa: E402
from deepteams.broker.recording.opening import RecorderOptions, open_recording  # noqa: E402
from deepteams.broker.recording.writer import FLUSH_INTERVAL_S  # noqa: E402
from deepteams.common.model.scenario import load  # noqa: E402
from deepteams.common.simulate import simulate  # noqa: E402
from deepteams.common.wire import (  # noqa: E402
    CLOUD,
    Batch,
    BatchRegister,
    Deep,
    Keys,
    Register,
    Report,
    State,
    encode,
)

SCENARIO = "example1-constrained"


def _putter(items: list[tuple], seqs: dict[str, int]):
    """``put(key, make)``: appends the inbox item of ``make(seq, stamp_ns)``, numbered per key."""
    t = time.time_ns()

    def put(key: str, make) -> None:
        nonlocal t
        seqs[key] = seqs.get(key, 0) + 1
        t += 1000
        items.append(("sample", t, key, encode(make(seqs[key], t)), False))

    return put


def stream(n: int, steps: int, run: str, per_process: int = 1) -> list[tuple]:
    """The inbox items of a run: (kind, t_ns, key, payload, cached); with ``per_process`` > 1,
    of a batched run (one Batch per group and step)."""
    sc = load(SCENARIO, overrides={"team.n": n, "team.T": steps})
    if per_process > 1:
        return batched_stream(sc, run, per_process), sc
    sim = simulate(sc)
    keys = Keys(run)
    items: list[tuple] = []
    seqs: dict[str, int] = {}
    put = _putter(items, seqs)

    for i in range(n):
        put(keys.register(i), lambda q, s, i=i: Register(i, -1, q, s, alpha=float(sc.alpha[i]),
                                                         c=(1.0,), gamma=1.0, r=(0.0, 0.0), pid=1))
    m = sim.xbar.shape[1]
    for k in range(steps):
        for i in range(n):
            x = sim.x[k, i]
            u = sim.u[k - 1, i] if k else np.zeros(sc.d_u)
            put(keys.state(i), lambda q, s, i=i, x=x, u=u, k=k: State(
                i, k, q, s, x=tuple(x.tolist()), contrib=tuple((sc.alpha[i] * x).tolist())[:m * sc.d_x],
                u_prev=tuple(u.tolist()), slack=0.0, solve_ns=100_000))
        xbar = tuple(sim.xbar[k].tolist())
        put(keys.deep, lambda q, s, k=k, xbar=xbar: Deep(CLOUD, k, q, s, xbar=xbar, X=xbar,
                                                         s=tuple(sc.s[k].tolist()), live=n))
    for i in [*range(n), CLOUD]:
        mine = {key: c for key, c in seqs.items() if keys.sender_of(key) == i}
        key = keys.report(i)
        put(key, lambda q, s, i=i, mine=mine, key=key: Report(
            i, -1, q, s, published=sum(mine.values()) + 1, per_key=json.dumps({**mine, key: 1})))
    return items, sc


def batched_stream(sc, run: str, K: int) -> list[tuple]:
    """:func:`stream`'s items for groups of K agents (agents/batch.py's messages)."""
    sim = simulate(sc)
    n, steps = sc.n, sc.T
    keys = Keys(run)
    groups = [(a, min(a + K, n) - 1) for a in range(0, n, K)]
    items: list[tuple] = []
    seqs: dict[str, int] = {}
    put = _putter(items, seqs)

    for a, b in groups:
        c = b - a + 1
        put(keys.group_register(a, b), lambda q, s, a=a, c=c: BatchRegister(
            a, -1, q, s, count=c, alpha=np.asarray(sc.alpha[a:a + c], float), c=np.ones((c, 1)),
            gamma=np.ones(c), r=np.zeros((c, sc.d_x)), pid=1, epoch=0))
    for k in range(steps):
        for a, b in groups:
            c = b - a + 1
            x = np.ascontiguousarray(sim.x[k, a:b + 1])
            u = np.ascontiguousarray(sim.u[k - 1, a:b + 1]) if k else np.zeros((c, sc.d_u))
            part = tuple((np.asarray(sc.alpha[a:b + 1], float) @ x).tolist())
            put(keys.batch(a, b), lambda q, s, a=a, c=c, x=x, u=u, k=k, part=part: Batch(
                a, k, q, s, count=c, x=x, u_prev=u, partial=part, slack=0.0, solve_ns=100_000))
        xbar = tuple(sim.xbar[k].tolist())
        put(keys.deep, lambda q, s, k=k, xbar=xbar: Deep(CLOUD, k, q, s, xbar=xbar, X=xbar,
                                                         s=tuple(sc.s[k].tolist()), live=n))
    for a, b in groups:
        mine = {key: c for key, c in seqs.items() if keys.sender_of(key) == a}
        key = keys.group_report(a, b)
        put(key, lambda q, s, a=a, mine=mine, key=key: Report(
            a, -1, q, s, published=sum(mine.values()) + 1, per_key=json.dumps({**mine, key: 1})))
    return items


def once(n: int, steps: int, out: Path, rate: float, profile: str | None = None,
         per_process: int = 1) -> dict:
    run = f"offline-{time.monotonic_ns() % 10**9}"
    items, sc = stream(n, steps, run, per_process)
    opts = RecorderOptions(run=run, connect=[], out=out / f"{run}.mcap",
                           scenario_text=sc.source, scenario_name=sc.name,
                           overrides={"team.n": n, "team.T": steps}, faults=False)
    rec = open_recording(opts)
    prof = None
    if profile:
        import cProfile
        prof = cProfile.Profile()
        prof.enable()
    c0 = time.process_time()
    # A live recorder's writer closes a chunk every FLUSH_INTERVAL_S: as many here per step.
    every = max(1, round(rate * FLUSH_INTERVAL_S)) * (-(-n // per_process) + 1)
    for j in range(0, len(items), every):
        rloop.feed(rec, items[j:j + every])
        rec.log.flush()
    rec.finish()
    c1 = time.process_time()
    if prof is not None:
        prof.disable()
        prof.dump_stats(profile)
    return {"us_per_message": 1e6 * (c1 - c0) / len(items), "messages": len(items),
            "us_per_row": 1e6 * (c1 - c0) / (n * steps), "ms_per_step": 1e3 * (c1 - c0) / steps,
            "bytes": (out / f"{run}.mcap").stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rate", type=float, default=35.0,
                    help="the live run's steps/s this emulates: the writer flushes (closes a chunk) "
                         "every FLUSH_INTERVAL_S of it (default 35, the README's run)")
    ap.add_argument("--per-process", type=int, default=1,
                    help="K: the stream of a batched run, one Batch per K agents and step")
    ap.add_argument("--profile", default=None)
    args = ap.parse_args()
    res = []
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.repeat):
            r = once(args.n, args.steps, Path(d), args.rate, args.profile if k == args.repeat - 1 else None,
                     args.per_process)
            res.append(r)
            print(f"  repeat {k + 1}: {r['us_per_message']:6.1f} us/message, {r['messages']} messages, "
                  f"{r['us_per_row']:.2f} us per agent row, {r['ms_per_step']:.2f} ms per step, "
                  f"{r['bytes'] / 1e6:.1f} MB", flush=True)
    print(f"n={args.n}, {args.steps} steps: median {statistics.median(r['us_per_message'] for r in res):.1f} "
          "us of recorder CPU per message (Zenoh's hand-off not included)")


if __name__ == "__main__":
    main()
