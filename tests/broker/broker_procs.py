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
from deepteams.common.wire import (
    CLOUD,
    Batch,
    BatchRegister,
    Deep,
    Event,
    Keys,
    Register,
    Report,
    State,
    encode,
)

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


def run_cli(*args: str, timeout: float = 120, env: dict | None = None) -> tuple[int, str, str]:
    """``deepteams ARGS`` to its end in a process of its own (exit code, stdout, stderr): a fork
    of the tests' launcher, as ``python -m deepteams.agents.cli ARGS`` would run it
    (tests/agents/tests_agents_procs.py, ``cli``)."""
    from tests_agents_procs import cli

    p = cli(*args, timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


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


def cloud_points(cloud: dict) -> np.ndarray:
    """The points of a ``foxglove.PointCloud`` message: a record array with ``xyz`` and ``rgba``
    (bytes r, g, b, a)."""
    import base64

    assert [f["name"] for f in cloud["fields"]] == ["x", "y", "z", "rgba"] and cloud["point_stride"] == 16
    packed = np.dtype([("xyz", "<f4", (3,)), ("rgba", "<u4")])
    raw = np.frombuffer(base64.b64decode(cloud["data"]), dtype=packed)
    out = np.zeros(len(raw), dtype=np.dtype([("xyz", "<f4", (3,)), ("rgba", "u1", (4,))]))
    out["xyz"] = raw["xyz"]
    for j, shift in enumerate((16, 8, 0, 24)):  # 0xAARRGGBB
        out["rgba"][:, j] = (raw["rgba"] >> shift) & 0xFF
    return out


def simulated_samples(sc: Scenario, keys: Keys, groups: tuple[tuple[int, int], ...] = ()):
    """The traffic of a broadcast run of ``sc`` as (key, payload), from the in-process simulator;
    ``groups`` (a, b): those agents publish one Batch per step (and a BatchRegister) instead of
    their States, as a group process does; the others one State each."""
    res = simulate(sc)
    grouped = {i for a, b in groups for i in range(a, b + 1)}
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
               gamma=float(sc.gamma[i]), r=tuple(sc.r[i])) for i in range(sc.n) if i not in grouped]
    for a, b in groups:
        ids = slice(a, b + 1)
        out.append(put(keys.group_register(a, b), BatchRegister, a, -1, count=b - a + 1,
                       alpha=sc.alpha[ids], c=sc.alpha[ids], gamma=sc.gamma[ids], r=sc.r[ids]))
    for k in range(sc.T):
        for i in range(sc.n):
            if i in grouped:
                continue
            u_prev = res.u[k - 1, i] if k else np.zeros(sc.d_u)
            out.append(put(keys.state(i), State, i, k, x=tuple(res.x[k, i]),
                           contrib=tuple(sc.alpha[i] * res.x[k, i]), u_prev=tuple(u_prev)))
        for a, b in groups:
            ids = slice(a, b + 1)
            u_prev = res.u[k - 1, ids] if k else np.zeros((b - a + 1, sc.d_u))
            partial = (sc.alpha[ids, None] * res.x[k, ids]).sum(axis=0)
            out.append(put(keys.batch(a, b), Batch, a, k, count=b - a + 1, x=res.x[k, ids], u_prev=u_prev,
                           partial=tuple(partial)))
        xbar = tuple(deep(res.x[k], sc.alpha))
        out.append(put(keys.deep, Deep, CLOUD, k, xbar=xbar, X=xbar, s=tuple(sc.s[k]), live=sc.n))
    out.append(put(keys.event(CLOUD), Event, CLOUD, 3, kind="attack", agent=1, text="agent 1 attacked"))
    for sender in [*(i for i in range(sc.n) if i not in grouped), *(a for a, _ in groups), CLOUD]:
        key = keys.group_report(*next(g for g in groups if g[0] == sender)) \
            if any(g[0] == sender for g in groups) else keys.report(sender)
        counts = dict(per_sender[sender])
        counts[key] = 1
        out.append(put(key, Report, sender, -1, per_key=json.dumps(counts)))
    return res, out
