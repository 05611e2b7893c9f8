"""Print how closely ``deepteams log replay`` keeps the recorded pacing, at several speeds.

    .venv/bin/python benchmarks/bench_replay_pacing.py [--speeds 1 4 0] [--steps 30]

Records one run (example1-constrained, 6 agents, 20 ms per step), then for each speed replays it
onto a fresh router with a recorder attached and compares the copy's span (first to last
payload, as stamped on arrival) with the original's divided by the speed. The baseline,
measured in the same run, is the original's own span; speed 0 (as fast as possible) is
reported as a fraction of it. Lateness: per message, arrival minus its due time (launch of the
replay + dt / speed); the tests assert only that no message is early.
Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from deepteams.broker.replay import iter_raw  # noqa: E402
from deepteams.common.runtime.bus import free_endpoint  # noqa: E402

CLI = [sys.executable, "-m", "deepteams.agents.cli"]
LOGCLI = [sys.executable, "-m", "deepteams.broker.logcli"]
ROUTER = """
import signal, sys, threading, zenoh
from deepteams.common.runtime.bus import make_config
stop = threading.Event()
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: stop.set())
with zenoh.open(make_config("router", listen=[sys.argv[1]])):
    print("listening", flush=True)
    while not stop.wait(0.1):
        pass
"""


def wait_line(proc: subprocess.Popen, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([proc.stdout], [], [], 0.1)[0] and text in proc.stdout.readline():
            return
    raise SystemExit(f"no {text!r} from {proc.args[:4]} within {timeout} s")


def times(path: Path) -> list[tuple[str, bytes, int]]:
    return [(s.key, s.payload, s.log_time_ns) for s in iter_raw(path) if s.payload is not None]


def replay_once(source: Path, run: str, speed: float, out: Path) -> tuple[float, list[float]]:
    """(span of the copy in s, lateness of each message in s)."""
    endpoint = free_endpoint()
    procs: list[subprocess.Popen] = []

    def start(argv):
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        procs.append(p)
        return p

    try:
        wait_line(start([sys.executable, "-c", ROUTER, endpoint]), "listening", 30)
        rec = start([*LOGCLI, "record", "--connect", endpoint, "--run", run, "--out", str(out),
                     "--wait", "20"])
        wait_line(rec, "recording", 30)
        launched = time.time_ns()
        rep = start([*LOGCLI, "replay", str(source), "--connect", endpoint, "--speed", str(speed)])
        rep.wait(600)
        rec.send_signal(signal.SIGINT)
        rec.wait(60)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
    orig = times(source)
    first = min(t for *_, t in orig)
    scale = 0.0 if speed == 0 else 1.0 / speed
    due = {(k, p): launched + (t - first) * scale for k, p, t in orig}
    copy = times(out)
    late = [(t - due[(k, p)]) / 1e9 for k, p, t in copy]
    span = (max(t for *_, t in copy) - min(t for *_, t in copy)) / 1e9
    return span, late


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 4.0, 0.0])
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        done = subprocess.run([*CLI, "run", "example1-constrained", "--n", "6", "--steps", str(args.steps),
                               "--period", "0.02", "--out", str(d / "run"), "--json", "--no-progress"],
                              capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            raise SystemExit(f"deepteams run failed:\n{done.stderr[-2000:]}")
        run = json.loads(done.stdout)["run"]
        source = d / "run" / "run.mcap"
        orig = times(source)
        base = (max(t for *_, t in orig) - min(t for *_, t in orig)) / 1e9
        print(f"original: {len(orig)} payloads over {base:.3f} s (the baseline)")
        for k, speed in enumerate(args.speeds):
            span, late = replay_once(source, run, speed, d / f"copy{k}.mcap")
            expected = base / speed if speed else 0.0
            ratio = (f"copy / expected {span / expected:.3f}" if speed
                     else f"copy / original {span / base:.3f}")
            print(f"speed {speed:g}: span {span:.3f} s (expected {expected:.3f} s), {ratio}; "
                  f"lateness median {statistics.median(late) * 1e3:.1f} ms, max {max(late) * 1e3:.1f} ms, "
                  f"min {min(late) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
