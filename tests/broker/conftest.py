"""Fixtures of the recorder, replay and analysis tests: real processes on loopback, real files.

``recorded_run`` (once per session): a cloud server (``deepteams broker``), a recorder
(``deepteams record``), and, only after the recorder said it is recording, six agent processes
(``deepteams agent``) of example1-constrained, T = 30, paced at 20 ms per step. This is the
order the supervisor uses, so nothing is published before the recorder listens.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # broker_procs (importlib mode has no packages)

from broker_procs import (  # noqa: E402
    CLI,
    NODE_DIR,
    SCENARIO,
    SIZE,
    STEPS,
    N,
    Procs,
    RecordedRun,
    new_run_id,
    run_cli,
)

from deepteams.common.model.scenario import load  # noqa: E402
from deepteams.common.runtime.bus import free_endpoint  # noqa: E402
from deepteams.common.runtime.views import result_npz


@pytest.fixture
def procs():
    p = Procs()
    try:
        yield p
    finally:
        p.close()


@pytest.fixture(scope="session")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> RecordedRun:
    d = tmp_path_factory.mktemp("recorded")
    endpoint, run = free_endpoint(), new_run_id("rec")
    mcap, report = d / "run.mcap", d / "recorder.json"
    ps = Procs()
    try:
        broker = ps.start([*CLI, "broker", SCENARIO, *SIZE, "--run", run, "--listen", endpoint,
                           "--period", "0.02", "--out", str(d)])
        rec = ps.recorder(endpoint, run, mcap, "--scenario", SCENARIO, *SIZE, "--report", str(report))
        agents = [ps.start([*CLI, "agent", SCENARIO, *SIZE, "--id", str(i), "--run", run,
                            "--connect", endpoint, "--out", str(d)]) for i in range(N)]
        # The supervisor's order at the end too: every agent has exited (each after its closing
        # Report), then the recorder is stopped and drains while the broker holds the router;
        # the broker, which stays while a recorder's token is there (at most 60 s), ends last.
        for a in agents:
            code, _, err = a.wait(120)
            assert code == 0, err[-2000:]
        code, out, err = rec.stop(signal.SIGINT)
        assert code == 0, err[-2000:]
        code, _, err = broker.wait(60)
        assert code == 0, err[-2000:]
    finally:
        ps.close()
    sc = load(SCENARIO, overrides={"team.n": N, "team.T": STEPS})
    x = np.full((sc.T, sc.n, sc.d_x), np.nan)
    u = np.zeros((sc.T, sc.n, sc.d_u))
    for i in range(N):
        with result_npz(d, i) as z:
            x[:, i], u[:, i] = z["x"], z["u"]
    return RecordedRun(d, mcap, json.loads(report.read_text()), run, sc, x, u, out)


@pytest.fixture(scope="session")
def node() -> str:
    """The node executable, after ``npm ci`` in tests/node if its packages are missing."""
    node_exe, npm_exe = shutil.which("node"), shutil.which("npm")
    if node_exe is None or npm_exe is None:
        pytest.fail("the conformance tests need Node.js >= 18 and npm on PATH; install them")
    if not (NODE_DIR / "node_modules" / ".package-lock.json").exists():
        done = subprocess.run([npm_exe, "ci", "--no-audit", "--no-fund"], cwd=NODE_DIR,
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"npm ci failed in {NODE_DIR}:\n{done.stderr}"
    return node_exe




@pytest.fixture(scope="session")
def grouped_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """``deepteams run`` with groups (--agents-per-process 4, n = 10: two groups of 4 and one
    of 2, each publishing one Batch per step) and its own recorder: the run directory and the
    summary it printed."""
    d = tmp_path_factory.mktemp("grouped")
    code, out, err = run_cli("run", "example1-attacked", "--n", "10", "--steps", "8",
                             "--agents-per-process", "4", "--out", str(d), "--json", "--no-progress",
                             timeout=300)
    assert code == 0, err[-3000:]
    return d, json.loads(out)
