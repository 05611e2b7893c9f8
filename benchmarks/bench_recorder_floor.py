"""The messaging floor of a broadcast run with a recorder, and what the recorder costs per message.

    .venv/bin/python benchmarks/bench_recorder_floor.py [--n 100] [--steps 300] [--repeat 3]
                                                        [--before COMMIT]

One router process plays the cloud server (it broadcasts a genuine Deep each step and waits for
the n States of the step); n client processes (forked, one Zenoh session each, the agents' lean
runtime) play the agents: each registers, then answers every Deep with a genuine State of the
next step, and sends its Report at the end. Nothing else runs: no QP, no server checks. A third
process records all of it (a subscriber on ``deepteams/<run>/**``), one of:

- ``bare``: takes every sample's key and bytes off Zenoh's callback into a queue that a second
  thread drains (the recorder's hand-off, doing nothing with them): the floor of a recorded run;
- ``recorder``: ``deepteams record`` of this checkout, with the run's scenario (every channel,
  derived ones included);
- ``before`` (with ``--before COMMIT``): ``deepteams record`` of that commit of this checkout
  (``git archive``, laid out as the installed package in a temporary directory first on
  PYTHONPATH), for a ratio against the code before a change measured in the same period.

With ``--run``, each round also times the real thing: ``deepteams run SCENARIO --n N --steps
STEPS --period 0`` (its own recorder; the README's main run), its steps/s against the floor.

Trials alternate (bare, recorder, before, run, bare, ...) so that a noisy machine shifts them alike.
Printed per trial and as medians: the steps/s of the stepping phase, and the recorder process's
CPU time (user + system, all its threads, from /proc) from the first timed step until it has
caught up, divided by the messages of the timed steps; then each variant's ratios to the bare
floor. Figures only; nothing is asserted. ``BENCH_CPROFILE=FILE``: the recorder runs under
cProfile (its main thread, where it records), the statistics in FILE; ``BENCH_DEBUG=1``: the CPU
readings.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import zenoh  # noqa: E402

from deepteams.common.runtime.bus import free_endpoint, make_config, use_lean_runtime  # noqa: E402
from deepteams.common.wire import CLOUD, Deep, Keys, Register, Report, State, encode  # noqa: E402

SCENARIO = "example1-constrained"
CLI = [sys.executable, "-m", "deepteams.agents.cli"]
BARE = r"""
import queue, signal, sys, threading, zenoh
from deepteams.common.runtime.bus import make_config
stop = threading.Event()
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: stop.set())
inbox = queue.SimpleQueue()
got = [0]

def drain():
    while True:
        item = inbox.get()
        if item is None:
            return
        got[0] += 1

worker = threading.Thread(target=drain)
worker.start()
with zenoh.open(make_config("client", connect=[sys.argv[1]])) as s:
    sub = s.declare_subscriber(sys.argv[2] + "/**",
                               lambda smp: inbox.put((str(smp.key_expr), smp.payload.to_bytes())))
    for _ in s.liveliness().get(sys.argv[2] + "/alive/*", timeout=5.0):
        pass
    print("recording", flush=True)
    while not stop.wait(0.05):
        pass
inbox.put(None)
worker.join()
print(f"received {got[0]}", flush=True)
"""

BARE_FIFO = r"""
import signal, sys, threading, zenoh
from deepteams.common.runtime.bus import make_config
stop = threading.Event()
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: stop.set())
got = [0]
with zenoh.open(make_config("client", connect=[sys.argv[1]])) as s:
    sub = s.declare_subscriber(sys.argv[2] + "/**", zenoh.handlers.FifoChannel(1 << 16))

    def drain():
        while True:
            try:
                smp = sub.recv()
            except Exception:
                return
            (str(smp.key_expr), smp.payload.to_bytes())
            got[0] += 1

    worker = threading.Thread(target=drain)
    worker.start()
    for _ in s.liveliness().get(sys.argv[2] + "/alive/*", timeout=5.0):
        pass
    print("recording", flush=True)
    while not stop.wait(0.05):
        pass
    sub.undeclare()
    worker.join()
print(f"received {got[0]}", flush=True)
"""


def package_of(commit: str, into: Path) -> Path:
    """The package ``deepteams`` of ``commit`` (pyproject's package-dir layout) under ``into``;
    the directory to put on PYTHONPATH."""
    src = into / "src"
    src.mkdir(parents=True)
    here = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "-C", str(here), "archive", commit], capture_output=True, check=True)
    subprocess.run(["tar", "x", "-C", str(src)], input=archive.stdout, check=True)
    pkg = into / "deepteams"
    pkg.mkdir()
    for f in (src / "agents" / "toplevel").iterdir():
        (pkg / f.name).symlink_to(f)
    for sub in ("agents", "broker", "common", "consensus", "scenarios"):
        (pkg / sub).symlink_to(src / sub)
    return into


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process (all its threads), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _threads_cpu(pid: int) -> str:
    """CPU seconds of a process's busiest threads, by name (BENCH_DEBUG)."""
    rows = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/stat") as f:
                head, rest = f.read().rsplit(")", 1)
        except OSError:
            continue
        fields = rest.split()
        rows.append(((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), head.split("(", 1)[1]))
    rows.sort(reverse=True)
    return ", ".join(f"{name} {cpu:.2f}" for cpu, name in rows[:6])


def _caught_up(pid: int, timeout: float = 20.0) -> float:
    """Wait (bounded) until the process's CPU time stops growing; its CPU time then."""
    deadline = time.monotonic() + timeout
    last = _cpu_s(pid)
    while time.monotonic() < deadline:
        time.sleep(0.2)
        now = _cpu_s(pid)
        if now - last < 0.004:
            return now
        last = now
    return last


def _router(endpoint: str, keys: Keys, n: int, warm: int, steps: int, w: int) -> None:
    with zenoh.open(make_config("router", listen=[endpoint])) as s:
        q: queue.SimpleQueue = queue.SimpleQueue()
        s.declare_subscriber(keys.all_states, lambda smp: q.put(None))
        s.declare_subscriber(keys.all_registers, lambda smp: q.put(None))
        pub = s.declare_publisher(keys.deep)
        os.write(w, b"R")
        for _ in range(n):  # every agent registered
            q.get()
        seq = 0
        t0 = 0.0
        xbar = (0.5, 0.5)
        for k in range(warm + steps):
            if k == warm:
                os.write(w, b"S")
                t0 = time.perf_counter()
            seq += 1
            pub.put(encode(Deep(CLOUD, k, seq, time.time_ns(), xbar=xbar, X=xbar, s=(2.0, 2.0), live=n)))
            for _ in range(n):
                q.get()
        rate = steps / (time.perf_counter() - t0)
        per_key = json.dumps({keys.deep: seq, keys.report(CLOUD): 1})
        s.put(keys.report(CLOUD), encode(Report(CLOUD, -1, 1, time.time_ns(), published=seq + 1,
                                                per_key=per_key)))
        time.sleep(0.3)
        os.write(w, f"E{rate}".encode())


def _agent(endpoint: str, keys: Keys, i: int, total: int) -> None:
    use_lean_runtime()  # the agents' Zenoh runtime
    x = np.array([0.1 * i, -0.1 * i])
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        sub = s.declare_subscriber(keys.deep)
        pub = s.declare_publisher(keys.state(i))
        time.sleep(0.5)
        s.put(keys.register(i), encode(Register(i, -1, 1, time.time_ns(), alpha=1.0, c=(1.0,), gamma=1.0,
                                                r=(0.0, 0.0), pid=os.getpid())))
        for k in range(total):
            sub.recv()
            x = 0.9 * x + 0.01
            pub.put(encode(State(i, k, k + 1, time.time_ns(), x=tuple(x.tolist()), contrib=tuple(x.tolist()),
                                 u_prev=(0.01, 0.01), slack=0.0, solve_ns=120_000)))
        per_key = {keys.register(i): 1, keys.state(i): total, keys.report(i): 1}
        s.put(keys.report(i), encode(Report(i, -1, 1, time.time_ns(), published=total + 2,
                                            per_key=json.dumps(per_key))))
        time.sleep(0.3)


def full_run(args: argparse.Namespace, out: Path) -> dict:
    """``deepteams run`` of the scenario with its recorder: the server's steps/s."""
    d = out / f"run-{time.monotonic_ns()}"
    argv = [*CLI, "run", SCENARIO, "--n", str(args.n), "--steps", str(args.steps), "--period", "0",
            "--out", str(d), "--json", "--no-progress"]
    p = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"deepteams run failed:\n{p.stderr[-2000:]}")
    summary = json.loads(p.stdout)
    return {"variant": "run", "steps_per_s": summary["steps_per_s"], "cpu_us_per_message": float("nan"),
            "complete": summary["recording"]["complete"]}


def trial(variant: str, args: argparse.Namespace, out: Path) -> dict:
    endpoint = free_endpoint()
    keys = Keys(f"floor-{os.getpid()}-{time.monotonic_ns() % 10**9}")
    name = f"{variant}-{keys.run}"
    warm = 5
    total = warm + args.steps
    r, w = os.pipe()
    router = os.fork()
    if router == 0:
        os.close(r)
        _router(endpoint, keys, args.n, warm, args.steps, w)
        os._exit(0)
    os.close(w)
    assert os.read(r, 1) == b"R"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if variant in ("bare", "fifo"):
        argv = [sys.executable, "-c", BARE if variant == "bare" else BARE_FIFO, endpoint, keys.root]
    else:
        argv = [*CLI, "record", "--connect", endpoint, "--run", keys.run, "--out", str(out / f"{name}.mcap"),
                "--scenario", SCENARIO, "--n", str(args.n), "--steps", str(total), "--wait", "20",
                "--report", str(out / f"{name}.json")]
        if variant == "before":
            env["PYTHONPATH"] = str(args.before)
    if os.environ.get("BENCH_CPROFILE") and variant == "recorder":  # the recorder's main thread profiled
        run = ("import cProfile, sys; from deepteams.agents.cli import main; sys.argv = ['deepteams'] + "
               f"{argv[3:]!r}; cProfile.run('main()', {os.environ['BENCH_CPROFILE']!r})")
        argv = [sys.executable, "-c", run]
    if os.environ.get("BENCH_PERF") and variant == "recorder":  # every thread, by shared object
        argv = ["perf", "record", "-q", "-e", "cpu-clock", "-F", "999", "-o", os.environ["BENCH_PERF"], "--",
                *argv]
    if os.environ.get("BENCH_PYSPY") and variant == "recorder":  # sampled, all threads, native frames
        argv = ["py-spy", "record", "--threads", "--rate", "250", "--format", "raw",
                "-o", os.environ["BENCH_PYSPY"], "--", *argv]
    rec = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                           start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = rec.stdout.readline()
        if "recording" in line:
            break
        if not line:
            raise SystemExit(f"the {variant} recorder did not start:\n{rec.stderr.read()[-3000:]}")
    kids = []
    for i in range(args.n):
        pid = os.fork()
        if pid == 0:
            os.close(r)
            _agent(endpoint, keys, i, total)
            os._exit(0)
        kids.append(pid)
    assert os.read(r, 1) == b"S"
    c0 = _cpu_s(rec.pid)
    end = os.read(r, 100).decode()
    rate = float(end[1:])
    c1 = _caught_up(rec.pid)
    if os.environ.get("BENCH_DEBUG"):
        print(f"    cpu {c0:.2f} -> {c1:.2f} s; by thread: {_threads_cpu(rec.pid)}", flush=True)
    for pid in kids:
        os.waitpid(pid, 0)
    os.killpg(rec.pid, signal.SIGINT)  # the recorder's own session (py-spy's too, when profiling)
    try:
        _, err = rec.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(rec.pid, signal.SIGKILL)
        _, err = rec.communicate()
    os.waitpid(router, 0)
    os.close(r)
    messages = args.steps * (args.n + 1)
    report = {}
    if variant not in ("bare", "fifo"):
        try:
            with open(out / f"{name}.json") as f:
                report = json.load(f)
        except OSError:
            raise SystemExit(f"the {variant} recorder wrote no report:\n{err[-3000:]}") from None
    return {"variant": variant, "steps_per_s": rate, "cpu_us_per_message": 1e6 * (c1 - c0) / messages,
            "complete": report.get("complete") if report else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100, help="agents (default 100)")
    ap.add_argument("--steps", type=int, default=300, help="timed steps per trial (default 300)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds of trials, alternating (default 3)")
    ap.add_argument("--run", action="store_true", help="also time deepteams run (the full system)")
    ap.add_argument("--before", default=None, metavar="COMMIT",
                    help="a commit of this checkout whose recorder to measure too (e.g. HEAD~3)")
    ap.add_argument("--fifo", action="store_true",
                    help="also a bare recorder that takes samples from a FIFO channel (no callback)")
    args = ap.parse_args()
    variants = ["bare", *(["fifo"] if args.fifo else []), "recorder", *(["before"] if args.before else []),
                *(["run"] if args.run else [])]
    results: dict[str, list[dict]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as d:
        if args.before:
            args.before = package_of(args.before, Path(d) / "before")
        for k in range(args.repeat):
            for v in variants:
                res = full_run(args, Path(d)) if v == "run" else trial(v, args, Path(d))
                results[v].append(res)
                print(f"  round {k + 1} {v:8s}: {res['steps_per_s']:6.1f} steps/s"
                      + ("" if v == "run" else f", recorder CPU {res['cpu_us_per_message']:6.1f} us/message")
                      + ("" if res["complete"] is None else f", recording complete: {res['complete']}"),
                      flush=True)
    print(f"n={args.n}, {args.steps} timed steps, {os.cpu_count()} cores, {args.repeat} round(s); medians:")
    med = {v: (statistics.median(r["steps_per_s"] for r in rs),
               statistics.median(r["cpu_us_per_message"] for r in rs)) for v, rs in results.items()}
    floor_sps, floor_cpu = med["bare"]
    for v, (sps, cpu) in med.items():
        cost = "" if v == "run" else (f", recorder CPU {cpu:6.1f} us/message ({cpu / floor_cpu:.1f} x the "
                                      "bare recorder's)")
        print(f"  {v:8s}: {sps:6.1f} steps/s ({sps / floor_sps:.2f} of the floor){cost}")
    if "before" in med:
        (sps, cpu), (sps0, cpu0) = med["recorder"], med["before"]
        print(f"  recorder / before: steps/s x {sps / sps0:.2f}, CPU per message x {cpu / cpu0:.2f}")


if __name__ == "__main__":
    main()
