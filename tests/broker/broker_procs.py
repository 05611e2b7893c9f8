"""Helpers of the recorder, replay and analysis tests: processes in their own sessions, always
killed at the end; the Node conformance check."""

from __future__ import annotations

import json
import os
import secrets
import select
import signal
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deepteams.common.control.gauge import deep
from deepteams.common.model.scenario import Scenario
from deepteams.common.simulate import simulate
from deepteams.common.wire import CLOUD, Deep, Event, Keys, Register, Report, State, encode

CLI = [sys.executable, "-m", "deepteams.agents.cli"]
LOGCLI = CLI  # the log commands are deepteams subcommands
NODE_DIR = Path(__file__).resolve().parents[1] / "node"
SCENARIO = "example1-constrained"
N, STEPS = 6, 30
SIZE = ["--n", str(N), "--steps", str(STEPS)]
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


class Proc:
    """A command in its own session; ``close()`` kills the whole session."""

    def __init__(self, argv: list[str], cwd: Path | None = None) -> None:
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True, cwd=cwd,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.first_line = ""

    def wait_line(self, text: str, timeout: float) -> str:
        """Block until stdout prints a line containing ``text``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.05)
            if ready:
                line = self.proc.stdout.readline()
                if text in line:
                    self.first_line = line
                    return line
                if not line and self.proc.poll() is not None:
                    break
        raise AssertionError(f"no {text!r} line within {timeout} s: {self.proc.stderr.read()[-2000:]}"
                             if self.proc.poll() is not None else f"no {text!r} line within {timeout} s")

    def wait(self, timeout: float) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> tuple[int, str, str]:
        self.proc.send_signal(sig)
        return self.wait(timeout)

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


class Procs:
    """Every process a test starts; ``close()`` kills them all."""

    def __init__(self) -> None:
        self.all: list[Proc] = []

    def start(self, argv: list[str], cwd: Path | None = None) -> Proc:
        p = Proc(argv, cwd)
        self.all.append(p)
        return p

    def recorder(self, endpoint: str, run: str, out: Path, *extra: str) -> Proc:
        p = self.start([*LOGCLI, "record", "--connect", endpoint, "--run", run, "--out", str(out),
                        "--wait", "20", *extra])
        p.wait_line("recording", 30)
        return p

    def router(self, endpoint: str) -> Proc:
        p = self.start([sys.executable, "-c", ROUTER, endpoint])
        p.wait_line("listening", 20)
        return p

    def close(self) -> None:
        for p in self.all:
            p.close()


def new_run_id(prefix: str) -> str:
    return f"{prefix}-{secrets.token_hex(3)}"


@dataclass(frozen=True)
class RecordedRun:
    dir: Path
    mcap: Path
    report: dict[str, Any]
    run: str
    scenario: Scenario
    x: np.ndarray  # (T, n, d_x): the agents' own result files, as the supervisor reads them
    u: np.ndarray  # (T, n, d_u)
    recorder_out: str


def validate(node: str, path: Path, *flags: str) -> tuple[int, dict[str, Any]]:
    """Run tests/node/validate.mjs (Foxglove's reader and official schemas) on ``path``."""
    done = subprocess.run([node, "validate.mjs", str(path), *flags], cwd=NODE_DIR,
                          capture_output=True, text=True, timeout=120)
    assert done.stdout.strip(), f"validate.mjs printed nothing:\n{done.stderr}"
    return done.returncode, json.loads(done.stdout.strip().splitlines()[-1])


def simulated_samples(sc: Scenario, keys: Keys):
    """The traffic of a broadcast run of ``sc`` as (key, payload), from the in-process simulator."""
    res = simulate(sc)
    seq: dict[str, int] = defaultdict(int)
    per_sender: dict[int, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    t = 1_700_000_000_000_000_000

    def put(key, cls, sender, step, **body):
        nonlocal t
        seq[key] += 1
        t += 1_000_000
        per_sender[sender][key] += 1
        return key, encode(cls(sender, step, seq[key], t, **body))

    out = [put(keys.register(i), Register, i, -1, alpha=float(sc.alpha[i]), c=(float(sc.alpha[i]),),
               gamma=float(sc.gamma[i]), r=tuple(sc.r[i])) for i in range(sc.n)]
    for k in range(sc.T):
        for i in range(sc.n):
            u_prev = res.u[k - 1, i] if k else np.zeros(sc.d_u)
            out.append(put(keys.state(i), State, i, k, x=tuple(res.x[k, i]),
                           contrib=tuple(sc.alpha[i] * res.x[k, i]), u_prev=tuple(u_prev)))
        xbar = tuple(deep(res.x[k], sc.alpha))
        out.append(put(keys.deep, Deep, CLOUD, k, xbar=xbar, X=xbar, s=tuple(sc.s[k]), live=sc.n))
    out.append(put(keys.event(CLOUD), Event, CLOUD, 3, kind="attack", agent=1, text="agent 1 attacked"))
    for sender in [*range(sc.n), CLOUD]:
        key = keys.report(sender)
        counts = dict(per_sender[sender])
        counts[key] = 1
        out.append(put(key, Report, sender, -1, per_key=json.dumps(counts)))
    return res, out
