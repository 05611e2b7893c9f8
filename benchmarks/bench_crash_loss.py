"""Print how much a SIGKILL loses: of an MCAP writer, and of the recorder process.

    .venv/bin/python benchmarks/bench_crash_loss.py [--repeat 5]

Writer: a child process writes small messages (about one every 0.5 ms, chunks of 4 KiB, the
default time-based flush) and is SIGKILLed at a random moment once its file has data; the loss
is the kill time minus the log time of the last message still readable. Baseline, measured in
the same run: the flush latency of the same writer in this process (time from a write until a
reader of the file sees it). Recorder: ``deepteams record`` on a router fed by a looping replay
of a small recorded run, SIGKILLed likewise; its baseline is the same flush latency.
Figures only; the tests assert properties (nothing readable before the kill is lost).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from deepteams.broker.recording.reader import read_messages  # noqa: E402
from deepteams.broker.recording.writer import FLUSH_INTERVAL_S, LogWriter  # noqa: E402
from deepteams.common.runtime.bus import free_endpoint  # noqa: E402

CLI = [sys.executable, "-m", "deepteams.agents.cli"]
LOGCLI = [sys.executable, "-m", "deepteams.broker.logcli"]
SCHEMA = {"type": "object", "properties": {"seq": {"type": "integer"}}, "required": ["seq"]}
CHILD = """
import sys, time
from deepteams.broker.recording.writer import LogWriter
log = LogWriter(sys.argv[1], chunk_size=4096)
log.channel("/s", "bench.S", {"type": "object"})
print("ready", flush=True)
deadline = time.monotonic() + 120.0
seq = 0
while time.monotonic() < deadline:
    log.write("/s", {"seq": seq, "pad": "x" * 40}, log_time_ns=time.time_ns(), sequence=seq)
    seq += 1
    time.sleep(0.0005)
"""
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


def readable(path: Path) -> list:
    return list(read_messages(path)) if path.exists() and path.stat().st_size else []


def wait_line(proc: subprocess.Popen, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([proc.stdout], [], [], 0.1)[0] and text in proc.stdout.readline():
            return
    raise SystemExit(f"no {text!r} from {proc.args[:4]} within {timeout} s")


def flush_latency_s(d: Path, samples: int = 40) -> float:
    """Median time from a write until the file shows it, in this process (the baseline)."""
    path = d / "latency.mcap"
    lat = []
    with LogWriter(path, chunk_size=4096) as log:
        log.channel("/s", "bench.S", SCHEMA)
        seq = 0
        for _ in range(samples):
            t0 = time.monotonic()
            target = seq
            deadline = t0 + 10
            while time.monotonic() < deadline:
                log.write("/s", {"seq": seq}, log_time_ns=time.time_ns(), sequence=seq)
                seq += 1
                time.sleep(0.0005)
                if seq % 20 == 0 and any(m.sequence == target for m in readable(path)):
                    break
            lat.append(time.monotonic() - t0)
    return statistics.median(lat)


def writer_loss_s(d: Path, k: int) -> float:
    path = d / f"killed{k}.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        wait_line(child, "ready", 60)
        deadline = time.monotonic() + 60
        while not readable(path) and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(random.uniform(0.2, 1.0))  # a random moment: the point of the measurement
        killed = time.time_ns()
        child.kill()
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    return (killed - max(m.log_time_ns for m in readable(path))) / 1e9


def recorder_loss_s(d: Path, source: Path, run: str, k: int) -> float:
    endpoint, out = free_endpoint(), d / f"rec{k}.mcap"
    procs = []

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
        start([*LOGCLI, "replay", str(source), "--connect", endpoint, "--loop",
               "--topics", f"deepteams/{run}/agent/*/state"])
        deadline = time.monotonic() + 60
        while not readable(out) and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(random.uniform(0.5, 1.5))
        killed = time.time_ns()
        rec.kill()
        rec.wait(10)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
    return (killed - max(m.log_time_ns for m in readable(out))) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5, help="kills per case (default 5)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        base = flush_latency_s(d)
        print(f"flush latency (baseline, in process): median {base * 1e3:.1f} ms "
              f"(FLUSH_INTERVAL_S = {FLUSH_INTERVAL_S * 1e3:.0f} ms)")
        loss = [writer_loss_s(d, k) for k in range(args.repeat)]
        print(f"writer SIGKILL loss over {args.repeat}: median {statistics.median(loss) * 1e3:.1f} ms, "
              f"max {max(loss) * 1e3:.1f} ms; max / baseline {max(loss) / base:.2f}")
        run_dir = d / "run"
        done = subprocess.run([*CLI, "run", "example1-constrained", "--n", "6", "--steps", "30",
                               "--period", "0.02", "--out", str(run_dir), "--json", "--no-progress"],
                              capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            raise SystemExit(f"deepteams run failed:\n{done.stderr[-2000:]}")
        run = json.loads(done.stdout)["run"]
        loss = [recorder_loss_s(d, run_dir / "run.mcap", run, k) for k in range(args.repeat)]
        print(f"recorder SIGKILL loss over {args.repeat}: median {statistics.median(loss) * 1e3:.1f} ms, "
              f"max {max(loss) * 1e3:.1f} ms; max / baseline {max(loss) / base:.2f}")


if __name__ == "__main__":
    main()
