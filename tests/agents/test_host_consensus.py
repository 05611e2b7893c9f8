"""``deepteams agent --mode consensus --ids SPEC`` against ``deepteams broker --mode consensus``:
two host commands on loopback, each with its own --out, every round through the broker's
router; the peers take no step before the broker has subscribed (it may come after them). A
peer killed -9 on one host is restarted from its journal there and the broker's
outputs (from the peers' results, received over Zenoh) stay exact; without restarts the host
fails naming it and the broker stops the run everywhere. Bad consensus options exit 2 naming
the flag; a broker whose peers never come exits 1 naming them instead of waiting for ever."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import Launched, wait_for

from deepteams.agents.cli import main
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint
from deepteams.common.simulate import simulate_informed
from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

pytestmark = pytest.mark.processes

N, T, K = 8, 200, 6
SC = ["example1-constrained", "--n", str(N), "--steps", str(T)]
CONSENSUS = ["--mode", "consensus", "--topology", "ring", "--rounds", str(K)]


def _team(tmp_path: Path, *host_args: str, broker_args: tuple[str, ...] = ()) -> tuple[
        Launched, Launched, Launched, Path]:
    ep = free_endpoint()
    run = ["--run", "ring"]
    broker = Launched("broker", *SC, *CONSENSUS, *run, "--listen", ep, "--out", str(tmp_path / "cloud"),
                      *broker_args)
    host = ["agent", *SC, *CONSENSUS, *run, "--connect", ep]
    a = Launched(*host, "--ids", "0-3", "--out", str(tmp_path / "a"), *host_args)
    b = Launched(*host, "--ids", "4-7", "--out", str(tmp_path / "b"))
    return broker, a, b, tmp_path / "cloud"


def _kill_once_stepping(host_out: Path, i: int) -> int:
    """SIGKILL agent i of a host once its journal holds a good part of the run (about step 100)."""
    jnl = host_out / "state" / f"agent-{i}.jnl"
    wait_for(lambda: (host_out / "pids.json").exists() and jnl.exists() and jnl.stat().st_size > 20_000,
             90, f"agent {i} stepping")
    pid = json.loads((host_out / "pids.json").read_text())["agents"][str(i)]
    os.kill(pid, signal.SIGKILL)
    return pid


def test_a_killed_peer_is_restarted_on_its_host_and_the_broker_output_is_exact(tmp_path: Path) -> None:
    broker, a, b, cloud = _team(tmp_path)
    try:
        killed = _kill_once_stepping(tmp_path / "a", 2)
        code_a, out_a, err_a = a.wait(180)
        code_b, _, err_b = b.wait(60)
        code, out, err = broker.wait(60)
    finally:
        for p in (a, b, broker):
            p.close()
    assert (code_a, code_b, code) == (0, 0, 0), (err_a[-1500:], err_b[-1500:], err[-1500:])
    assert "4 agents on this host finished (1 restart)" in out_a
    assert json.loads((tmp_path / "a" / "pids.json").read_text())["agents"]["2"] != killed
    summary = json.loads((cloud / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["agent_status"] == {"finished": N}, summary
    # The in-process twin of the protocol (W^K per step, equal to `deepteams run --mode consensus`
    # to 1e-12: tests/consensus/test_node.py): the restart changed nothing.
    sc = load("example1-constrained", overrides={"team.n": N, "team.T": T})
    topo = build_topology(ConsensusConfig(topology="ring", rounds=K), N, sc.x0, seed=sc.seed)
    twin = simulate_informed(sc, ConsensusEstimator(topo, None))
    with np.load(cloud / "trajectory.npz") as z:
        np.testing.assert_allclose(z["x"], twin.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(z["u"], twin.u, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(twin.cost, rel=1e-9)


def test_a_peer_lost_for_good_fails_its_host_and_the_broker_stops_the_others(tmp_path: Path) -> None:
    """Without restarts the killed peer's host fails naming it (and stops its other peers); the
    broker gives them --register-timeout to come back, then fails naming them and stops host B's
    peers, which would otherwise wait --round-timeout (5 s) for each of their remaining rounds
    with a lost neighbour (about 170 steps x 6 rounds here)."""
    broker, a, b, cloud = _team(tmp_path, "--restarts", "0", broker_args=("--register-timeout", "8"))
    try:
        _kill_once_stepping(tmp_path / "a", 2)
        code_a, _, err_a = a.wait(120)
        code, _, err = broker.wait(60)
        code_b, _, err_b = b.wait(60)
    finally:
        for p in (a, b, broker):
            p.close()
    assert code_a == 1 and "agent 2 exited with code -9" in err_a, err_a[-2000:]
    # Agent 2 first: host A's other peers went a moment later (host A stopped them on failing).
    assert code == 1 and "agent 2 left the run without a result" in err, err[-2000:]
    assert code_b == 1 and "stopped: failed: agent 2 left the run" in err_b, err_b[-2000:]
    summary = json.loads((cloud / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["cost"] is None
    assert summary["agents_reporting"] == 0  # host B's peers were stopped: no result is a finished one


ROUTER = r"""
import collections, sys, time
from pathlib import Path
from deepteams.common.runtime.bus import make_config, open_session
from deepteams.common.wire import Keys

ep, keys, log, stop = sys.argv[1], Keys(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
seen = collections.deque()

def note(what):
    return lambda sample: seen.append(f"{what} {sample.key_expr} {sample.kind}\n")  # only hands over

with open_session(make_config("router", listen=[ep]), "test router") as s:
    subs = [s.liveliness().declare_subscriber(keys.all_alive, note("token"), history=True),
            s.liveliness().declare_subscriber(keys.recorder_alive, note("recorder"), history=True),
            s.declare_subscriber(keys.all_states, note("state"))]
    deadline = time.monotonic() + 300
    with log.open("a") as f:
        while not stop.exists() and time.monotonic() < deadline:
            while seen:
                f.write(seen.popleft())
            f.flush()
            time.sleep(0.02)
    for sub in subs:
        sub.undeclare()
"""


@pytest.mark.parametrize("recorder_first", [False, True], ids=["alone", "after-a-recorder"])
def test_the_peers_take_no_step_before_the_broker_subscribes(tmp_path: Path, recorder_first: bool) -> None:
    """The hosts' peers connect to an external router (in a child interpreter: this process
    opens no session) long before the broker, a client of it (--connect), comes: they wait for
    its subscriptions (consensus.node.Node.wait_for_broker), then run exactly. They used to
    step without it: on the broker's own router they were accepted ~0.5 s before it subscribed
    (zenoh.open returns that long after listening), and a peer lost meanwhile was reported as
    never having appeared (the flake of the test above, under load). ``after-a-recorder``: a
    recorder of the run's ``**`` is there first, whose subscription matches every key of the
    peers (they once waited only for a subscriber of their Report: this one let them step)."""
    ep = free_endpoint()
    log, stop = tmp_path / "router.log", tmp_path / "stop"
    router = subprocess.Popen([sys.executable, "-c", ROUTER, ep, "late", str(log), str(stop)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    short = [*SC[:-1], "20", "--run", "late"]  # T = 20
    host = ["agent", *short, *CONSENSUS, "--connect", ep]
    procs: list[Launched] = []

    def lines(what: str) -> set[str]:
        text = log.read_text() if log.exists() else ""
        return {ln.split()[1] for ln in text.splitlines() if ln.startswith(what + " ") and ln.endswith("PUT")}

    try:
        if recorder_first:
            procs.append(Launched("record", "--connect", ep, "--run", "late",
                                  "--out", str(tmp_path / "r.mcap")))
            wait_for(lambda: lines("recorder"), 60, "the recorder's token on the router")
        a = Launched(*host, "--ids", "0-3", "--out", str(tmp_path / "a"))
        b = Launched(*host, "--ids", "4-7", "--out", str(tmp_path / "b"))
        procs += [a, b]
        wait_for(lambda: len(lines("token")) == N, 90, "the 8 peers' tokens on the router")
        time.sleep(2.0)  # every neighbour there: without the wait they would be stepping by now
        assert not lines("state"), sorted(lines("state"))
        broker = Launched("broker", *short, *CONSENSUS, "--connect", ep, "--out", str(tmp_path / "cloud"))
        procs.append(broker)
        code, _, err = broker.wait(120)
        code_a, _, err_a = a.wait(60)
        code_b, _, err_b = b.wait(60)
    finally:
        stop.touch()
        for p in procs:
            p.close()
        try:
            router.wait(30)
        finally:
            if router.poll() is None:
                router.kill()
                router.wait(10)
    assert (code, code_a, code_b) == (0, 0, 0), (err[-1500:], err_a[-1500:], err_b[-1500:])
    assert router.returncode == 0, router.stderr.read()[-1500:] if router.stderr else ""
    assert len(lines("state")) == N  # the router had them, once the broker was there
    summary = json.loads((tmp_path / "cloud" / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["agent_status"] == {"finished": N}, summary


def test_a_broker_whose_peers_never_come_fails_naming_them(tmp_path: Path) -> None:
    broker = Launched("broker", *SC, *CONSENSUS, "--run", "alone", "--listen", free_endpoint(),
                      "--out", str(tmp_path), "--register-timeout", "1")
    try:
        code, _, err = broker.wait(60)
    finally:
        broker.close()
    assert code == 1 and "agents 0, 1, 2, 3, 4, 5, 6, 7 never appeared within 1 s" in err, err[-1000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["cost"] is None and "never appeared" in summary["error"]


def test_a_host_given_other_consensus_options_fails_the_broker_naming_its_agents(tmp_path: Path) -> None:
    """Host B runs K = 5 where the broker and host A run K = 6 (short round timeouts: the run
    goes on, inexact). Each result says which options it ran: the broker fails naming 4-7."""
    ep = free_endpoint()
    short = [*SC[:-1], "20", "--run", "mixed", "--round-timeout", "0.05"]  # T = 20
    broker = Launched("broker", *short, *CONSENSUS, "--listen", ep, "--out", str(tmp_path / "cloud"))
    a = Launched("agent", *short, *CONSENSUS, "--connect", ep, "--ids", "0-3", "--out", str(tmp_path / "a"))
    b = Launched("agent", *short, *CONSENSUS[:-1], str(K - 1), "--connect", ep, "--ids", "4-7",
                 "--out", str(tmp_path / "b"))
    try:
        code, _, err = broker.wait(120)
        codes = (a.wait(60)[0], b.wait(60)[0])
    finally:
        for p in (a, b, broker):
            p.close()
    assert code == 1 and "agents 4, 5, 6, 7 ran other consensus options" in err, err[-2000:]
    assert codes == (0, 0)  # each host ran what it was told
    summary = json.loads((tmp_path / "cloud" / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["collected"]["other_options"] == [4, 5, 6, 7]


@pytest.mark.parametrize(("args", "flag"), [
    (["broker", *SC, "--run", "r", "--mode", "consensus"], "--rounds"),
    (["agent", *SC, "--run", "r", "--ids", "0-3", "--mode", "consensus"], "--rounds"),
    (["agent", *SC, "--run", "r", "--ids", "0-3", *CONSENSUS, "--agents-per-process", "2"],
     "--agents-per-process"),
    (["broker", *SC, "--run", "r", *CONSENSUS, "--listen", "tls/127.0.0.1:1"], "--listen"),
])
def test_bad_consensus_options_exit_2_naming_the_flag(args: list[str], flag: str, capsys) -> None:
    assert main(args) == 2
    assert flag in capsys.readouterr().err
