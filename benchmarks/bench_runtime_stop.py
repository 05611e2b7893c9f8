"""Print how long ``deepteams run`` takes to stop everything after SIGINT.

    .venv/bin/python benchmarks/bench_runtime_stop.py [--n 4] [--repeat 3]

Starts ``deepteams run example1 --n N --period 0.05``, waits until a Zenoh client of the run's
router has seen the cloud broadcast of step 5, sends SIGINT and measures the time until the
supervisor has exited and no process of its session is left. The baseline, measured in the same
run, is the launch time the run reports itself (``launch_s``: forks until every agent
registered). Figures only; the test asserts that everything stops and says so.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import zenoh  # noqa: E402

from deepteams.common.runtime.bus import free_endpoint, make_config  # noqa: E402
from deepteams.common.wire import Keys, decode  # noqa: E402

CLI = [sys.executable, "-m", "deepteams.agents.cli"]


def session_members(sid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                out.append(int(entry))
    return out


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.01)
    raise SystemExit(f"timed out waiting for {what}")


def accepting(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


def one(n: int, k: int) -> tuple[float, float]:
    """(seconds from SIGINT until nothing is left, launch_s of the run)."""
    endpoint, run = free_endpoint(), f"stop{k}-{os.getpid()}"
    with tempfile.TemporaryDirectory() as out:
        proc = subprocess.Popen([*CLI, "run", "example1", "--n", str(n), "--period", "0.05", "--listen",
                                 endpoint, "--run", run, "--out", out, "--json", "--no-progress"],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                start_new_session=True)
        try:
            wait_for(lambda: accepting(endpoint), 60, "the run's router")
            step = [-1]
            with zenoh.open(make_config("client", connect=[endpoint])) as s:
                seen = threading.Event()

                def on(sample):
                    step[0] = max(step[0], decode(sample.payload.to_bytes()).step)
                    if step[0] >= 5:
                        seen.set()

                sub = s.declare_subscriber(Keys(run).deep, on)
                if not seen.wait(60):
                    raise SystemExit("no broadcast of step 5 within 60 s")
                sub.undeclare()
            t0 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            out_text, _ = proc.communicate(timeout=120)
            wait_for(lambda: not session_members(proc.pid), 60, "the run's processes to exit")
            stop_s = time.monotonic() - t0
            return stop_s, float(json.loads(out_text)["launch_s"])
        finally:
            for pid in session_members(proc.pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = [one(args.n, k) for k in range(args.repeat)]
    stops, launches = [r[0] for r in rows], [r[1] for r in rows]
    print(f"n = {args.n}, {args.repeat} runs: SIGINT to nothing left median {statistics.median(stops):.3f} s "
          f"(max {max(stops):.3f} s); launch median {statistics.median(launches):.3f} s (baseline); "
          f"stop / launch {statistics.median(stops) / statistics.median(launches):.2f}")


if __name__ == "__main__":
    main()
