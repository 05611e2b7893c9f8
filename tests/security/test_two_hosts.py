"""Two hosts over mutual TLS: two network namespaces joined by a veth pair, as in the README.

Host A (namespace ``dt-a-<pid>``, 10.77.0.1/24) runs ``deepteams broker --listen
tls/0.0.0.0:7447 --certs ... --out`` and agents 0..2 connecting to ``tls/127.0.0.1:7447``; host
B (``dt-b-<pid>``, 10.77.0.2/24) runs agents 3..5 connecting to ``tls/10.77.0.1:7447``. Each
host gets only ``ca.pem`` and the certificates of the roles it runs (made with ``deepteams certs
--host 10.77.0.1``). The server's summary.json and trajectory.npz, rebuilt from what it
received, and every agent's own file equal ``deepteams solve``.

The test creates the namespaces and removes them itself, also on failure. It needs root and
iproute2's ``ip netns``; without them it fails (it never skips).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import session_members

from deepteams.agents.cli import main
from deepteams.common.model.scenario import load
from deepteams.common.runtime.views import result_npz
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

SCENARIO = "example1-constrained"
N, T = 6, 20
ADDR_A, ADDR_B = "10.77.0.1", "10.77.0.2"
PORT = 7447  # each namespace has its own ports
ON_A, ON_B = range(0, 3), range(3, N)
RUN_S = 180.0
CLI = [sys.executable, "-m", "deepteams.agents.cli"]


def _ip(*args: str) -> None:
    ip = shutil.which("ip")
    if ip is None:
        pytest.fail("this test needs iproute2's `ip` (ip netns) and root; it does not skip")
    done = subprocess.run([ip, *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        pytest.fail(f"`ip {' '.join(args)}` failed ({done.returncode}): {done.stderr.strip()} "
                    "(this test needs root and network namespaces; it does not skip)")


@pytest.fixture
def hosts() -> Iterator[tuple[str, str]]:
    """Two namespaces joined by a veth pair; removed afterwards whatever happened."""
    pid = os.getpid()
    a, b = f"dt-a-{pid}", f"dt-b-{pid}"
    veth_a, veth_b = f"dta{pid % 100000}", f"dtb{pid % 100000}"
    made: list[str] = []
    try:
        for ns in (a, b):
            _ip("netns", "add", ns)
            made.append(ns)
        # Created right inside the namespaces: no name is ever taken in the root namespace.
        _ip("link", "add", veth_a, "netns", a, "type", "veth", "peer", "name", veth_b, "netns", b)
        for ns, dev, addr in ((a, veth_a, ADDR_A), (b, veth_b, ADDR_B)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in reversed(made):  # deleting a namespace removes its veth end (and the pair)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


class Host:
    """Commands run inside one namespace, each in its own session; ``close`` ends them all."""

    def __init__(self, ns: str) -> None:
        self.ns = ns
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns, *CLI, *args],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        self.procs.append((name, proc))
        return proc

    def wait(self, deadline: float) -> dict[str, tuple[int, str]]:
        out = {}
        for name, proc in self.procs:
            try:
                _, err = proc.communicate(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} on {self.ns} did not finish within {RUN_S:g} s")
            out[name] = (proc.returncode, err)
        return out

    def close(self) -> None:
        for _, proc in self.procs:  # our own children and their sessions only, by pid
            for pid in session_members(proc.pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


def _host_certs(all_certs: Path, dest: Path, roles: list[str]) -> Path:
    """What one machine receives: the CA certificate and its own roles' files (never ca.key)."""
    dest.mkdir(mode=0o700, parents=True)
    for name in ["ca.pem", *(f"{r}.{ext}" for r in roles for ext in ("pem", "key"))]:
        shutil.copy2(all_certs / name, dest / name)
    return dest


def test_server_and_agents_on_two_hosts_over_mutual_tls(tmp_path, hosts) -> None:
    ns_a, ns_b = hosts
    certs = tmp_path / "certs"
    assert main(["certs", str(certs), "--n", str(N), "--host", ADDR_A]) == 0
    certs_a = _host_certs(certs, tmp_path / "a" / "certs", ["server", *(f"agent-{i}" for i in ON_A)])
    certs_b = _host_certs(certs, tmp_path / "b" / "certs", [f"agent-{i}" for i in ON_B])
    out_a, out_b = tmp_path / "a" / "logs", tmp_path / "b" / "logs"
    common = [SCENARIO, "--n", str(N), "--steps", str(T), "--run", "demo"]
    host_a, host_b = Host(ns_a), Host(ns_b)
    try:
        host_a.start("broker", "broker", *common, "--listen", f"tls/0.0.0.0:{PORT}",
                     "--certs", str(certs_a), "--out", str(out_a))
        for i in ON_A:
            host_a.start(f"agent {i}", "agent", *common, "--id", str(i), "--connect",
                         f"tls/127.0.0.1:{PORT}", "--certs", str(certs_a), "--out", str(out_a))
        for i in ON_B:
            host_b.start(f"agent {i}", "agent", *common, "--id", str(i), "--connect",
                         f"tls/{ADDR_A}:{PORT}", "--certs", str(certs_b), "--out", str(out_b))
        deadline = time.monotonic() + RUN_S
        codes = {**host_a.wait(deadline), **host_b.wait(deadline)}
    finally:
        host_a.close()
        host_b.close()
    assert all(code == 0 for code, _ in codes.values()), {k: (c, e[-800:]) for k, (c, e) in codes.items()}

    sc = load(SCENARIO, overrides={"team.n": N, "team.T": T})
    ref = simulate(sc, "decomposed")
    summary = json.loads((out_a / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["secure"] is True, summary
    assert summary["n"] == N and summary["T"] == T and summary["stragglers"] == 0
    assert summary["cost"] == ref.cost and summary["max_violation"] == ref.max_violation
    assert summary["agents_reporting"] == N  # every agent's closing Report reached the server
    with np.load(out_a / "trajectory.npz") as z:
        for name in ("x", "u", "xbar"):
            assert np.array_equal(z[name], getattr(ref, name)), name
    # Each agent's own record, on its own host, agrees too.
    for i in range(N):
        with result_npz((out_a if i in ON_A else out_b), i) as z:
            assert np.array_equal(z["x"], ref.x[:, i]) and np.array_equal(z["u"], ref.u[:, i]), i
            assert json.loads(str(z["meta"]))["status"] == "finished"
