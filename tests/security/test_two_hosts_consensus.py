"""A consensus ring across two hosts, through the broker's router, over mutual TLS (issue 28, item 2).

Three network namespaces: the cloud C (``deepteams broker --mode consensus``) and hosts A and B,
each joined to C by its own veth pair (10.78.1.0/24 and 10.78.2.0/24) and with no route to the
other: the ring's links 3-4 and 7-0 can only go through the router in C. Host A runs agents 0-3
and host B agents 4-7, each by one ``deepteams agent --ids ... --mode consensus`` command with
its own --out and only its own certificates. K = 6 rounds. The broker's --out (summary.json and
trajectory.npz, from the peers' results received over Zenoh) equals ``deepteams run --mode
consensus`` on one machine to 1e-9 (in fact bit for bit).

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
from tests_agents_procs import run_json, session_members

from deepteams.agents.cli import main

pytestmark = pytest.mark.processes

N, T, K = 8, 20, 6
C_TO_A, A_ADDR = "10.78.1.1", "10.78.1.2"
C_TO_B, B_ADDR = "10.78.2.1", "10.78.2.2"
PORT = 7447
ON_A, ON_B = "0-3", "4-7"
RUN_S = 180.0
CLI = [sys.executable, "-m", "deepteams.agents.cli"]
COMMON = ["example1-constrained", "--n", str(N), "--steps", str(T), "--mode", "consensus",
          "--topology", "ring", "--rounds", str(K)]


def _ip(*args: str) -> None:
    ip = shutil.which("ip")
    if ip is None:
        pytest.fail("this test needs iproute2's `ip` (ip netns) and root; it does not skip")
    done = subprocess.run([ip, *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        pytest.fail(f"`ip {' '.join(args)}` failed ({done.returncode}): {done.stderr.strip()} "
                    "(this test needs root and network namespaces; it does not skip)")


@pytest.fixture
def hosts() -> Iterator[tuple[str, str, str]]:
    """Namespaces C, A, B; A and B each linked to C only. Removed afterwards whatever happened."""
    tag = os.getpid()
    names = [f"dtc-{h}-{tag}" for h in "cab"]
    made: list[str] = []
    try:
        for ns in names:
            _ip("netns", "add", ns)
            made.append(ns)
        c = names[0]
        for ns, h, c_addr, addr in ((names[1], "a", C_TO_A, A_ADDR), (names[2], "b", C_TO_B, B_ADDR)):
            dev_c, dev_h = f"dtc{h}{tag % 10000}", f"dth{h}{tag % 10000}"
            # Created right inside the namespaces: no name is ever taken in the root namespace.
            _ip("link", "add", dev_c, "netns", c, "type", "veth", "peer", "name", dev_h, "netns", ns)
            _ip("-n", c, "addr", "add", f"{c_addr}/24", "dev", dev_c)
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev_h)
            _ip("-n", c, "link", "set", dev_c, "up")
            _ip("-n", ns, "link", "set", dev_h, "up")
        for ns in names:
            _ip("-n", ns, "link", "set", "lo", "up")
        yield c, names[1], names[2]
    finally:
        for ns in reversed(made):  # deleting a namespace removes its veth ends (and the pairs)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


class Host:
    """Commands run inside one namespace, each in its own session; ``close`` ends them all."""

    def __init__(self, ns: str) -> None:
        self.ns = ns
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, *args: str) -> None:
        self.procs.append((name, subprocess.Popen(["ip", "netns", "exec", self.ns, *CLI, *args],
                                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                                  text=True, start_new_session=True)))

    def wait(self, deadline: float) -> dict[str, tuple[int, str]]:
        got = {}
        for name, proc in self.procs:
            try:
                _, err = proc.communicate(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} on {self.ns} did not finish within {RUN_S:g} s")
            got[name] = (proc.returncode, err)
        return got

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


def test_a_consensus_ring_across_two_hosts_equals_the_one_machine_run(tmp_path, hosts) -> None:
    ns_c, ns_a, ns_b = hosts
    certs = tmp_path / "certs"
    assert main(["certs", str(certs), "--n", str(N), "--host", C_TO_A, "--host", C_TO_B]) == 0
    certs_c = _host_certs(certs, tmp_path / "c" / "certs", ["server"])
    certs_a = _host_certs(certs, tmp_path / "a" / "certs", [f"agent-{i}" for i in range(4)])
    certs_b = _host_certs(certs, tmp_path / "b" / "certs", [f"agent-{i}" for i in range(4, N)])
    out_c, out_a, out_b = (tmp_path / h / "out" for h in "cab")
    run = ["--run", "ring2"]
    cloud, host_a, host_b = Host(ns_c), Host(ns_a), Host(ns_b)
    try:
        cloud.start("broker", "broker", *COMMON, *run, "--listen", f"tls/0.0.0.0:{PORT}",
                    "--certs", str(certs_c), "--out", str(out_c))
        host_a.start("host A", "agent", *COMMON, *run, "--ids", ON_A, "--connect", f"tls/{C_TO_A}:{PORT}",
                     "--certs", str(certs_a), "--out", str(out_a))
        host_b.start("host B", "agent", *COMMON, *run, "--ids", ON_B, "--connect", f"tls/{C_TO_B}:{PORT}",
                     "--certs", str(certs_b), "--out", str(out_b))
        deadline = time.monotonic() + RUN_S
        codes = {**host_a.wait(deadline), **host_b.wait(deadline), **cloud.wait(deadline)}
    finally:
        for h in (host_a, host_b, cloud):
            h.close()
    assert all(code == 0 for code, _ in codes.values()), {k: (c, e[-800:]) for k, (c, e) in codes.items()}

    ref = run_json("run", *COMMON, "--out", str(tmp_path / "one"), "--no-record")
    got = json.loads((out_c / "summary.json").read_text())
    assert got["status"] == "finished" and got["secure"] is True and got["mode"] == "consensus"
    assert got["agents_reporting"] == N and got["agent_status"] == {"finished": N}
    assert got["stragglers"] == 0 and got["collected"]["rejected"] == []
    for key in ("cost", "max_violation", "deep_error"):
        assert got[key] == pytest.approx(ref[key], rel=0, abs=1e-9), key
    with np.load(out_c / "trajectory.npz") as z, np.load(tmp_path / "one" / "trajectory.npz") as r:
        for name in ("x", "u", "xbar", "xhat"):
            np.testing.assert_allclose(z[name], r[name], rtol=0, atol=1e-9, err_msg=name)
    # Each host kept its own agents' journals; the broker's results came over Zenoh, not from them.
    for out, ids in ((out_a, range(4)), (out_b, range(4, N))):
        assert sorted(p.name for p in (out / "state").iterdir()) == sorted(
            [f"agent-{i}.jnl" for i in ids] + ["supervisor.jnl"])
    assert {f"agent-{i}.jnl" for i in range(N)} <= {p.name for p in (out_c / "state").iterdir()}
