"""System tests: real agent processes and a real cloud server over Zenoh on loopback.

Every wait is on something observable (a process, a line, a message seen on the bus) and has a
bound; no figure of time is asserted (benchmarks/bench_runtime_stop.py prints those).
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from oracles import joint_lq_open_loop, metropolis, ring_adjacency
from tests_agents_procs import Launched, run_json, wait_for  # noqa: F401  (see conftest)

from deepteams.agents.summary import server_report
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint, make_config
from deepteams.common.runtime.views import recording_report
from deepteams.common.simulate import simulate
from deepteams.common.wire import CLOUD, Keys, decode

pytestmark = pytest.mark.processes

CONTRACT = ("cost", "max_violation", "n", "T", "mode", "wall_s", "steps_per_s", "launch_s",
            "messages", "bytes")


def _accepting(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


class DeepWatcher:
    """A Zenoh client of a run's router that keeps the step of the last cloud broadcast seen."""

    def __init__(self, endpoint: str, run: str, timeout: float = 30.0) -> None:
        wait_for(lambda: _accepting(endpoint), timeout, f"the run's router on {endpoint}")
        self.step = -1
        self.seen = threading.Event()
        self.endpoint = endpoint
        self.session = zenoh.open(make_config("client", connect=[endpoint]))
        self.sub = self.session.declare_subscriber(Keys(run).deep, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.step = max(self.step, decode(sample.payload.to_bytes()).step)
        self.seen.set()

    def wait_step(self, step: int, timeout: float) -> int:
        wait_for(lambda: self.step >= step, timeout, f"a cloud broadcast of step {step}")
        return self.step

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def launch_watched(*args: str, run: str) -> tuple[Launched, DeepWatcher]:
    endpoint = free_endpoint()
    launched = Launched(*args, "--listen", endpoint, "--run", run)
    try:
        return launched, DeepWatcher(endpoint, run)
    except BaseException:
        launched.close()
        raise


def channel_counts(run_dir: Path) -> dict[str, int]:
    """Messages written per key by the run's recorder (it checks them against every Report)."""
    rep = recording_report(run_dir)
    assert rep["complete"] and rep["totals"]["missing"] == 0
    return {k: c["written"] for k, c in rep["channels"].items()}


def assert_broadcast_traffic(run_dir: Path, summary: dict, n: int, T: int) -> None:
    """Exact counts where the protocol fixes them: per step one state per agent and one
    broadcast; one parameter message, one stop and one Report per process. Registrations are
    retried with back-off when unanswered, so only at least one each."""
    counts = channel_counts(run_dir)
    keys = Keys(summary["run"])
    for i in range(n):
        assert counts[keys.state(i)] == T, i
        assert counts[keys.report(i)] == 1, i
        assert counts[keys.register(i)] >= 1, i
    assert counts[keys.deep] == T
    assert counts[keys.params] == counts[keys.report(CLOUD)] == counts[keys.ctl("stop")] == 1
    assert summary["messages"] == sum(counts.values())


@pytest.mark.parametrize("name", ["example1", "example1-attacked", "example1-constrained"])
def test_broadcast_reproduces_the_in_process_simulator(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--mode", "broadcast", "--n", "10", "--out", str(tmp_path))
    for key in CONTRACT:
        assert key in summary, key
    assert summary["status"] == "finished" and summary["mode"] == "broadcast"
    sc = load(name, overrides={"team.n": 10})
    ref = simulate(sc, "decomposed")
    with np.load(tmp_path / "trajectory.npz") as f:
        x, u = f["x"], f["u"]
        np.testing.assert_allclose(x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["xbar"], ref.xbar, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    assert summary["max_violation"] == ref.max_violation
    assert_broadcast_traffic(tmp_path, summary, 10, 100)
    if sc.constraints is None:
        # An anchor outside the project's solvers (the simulator shares their code): without
        # constraints or noise the run must follow the optimal trajectory of the joint problem,
        # one sparse linear system over all agents and steps (oracles.py), and cost what the
        # file's cost says. (Constrained optimality: tests/common/test_kkt.py.)
        x_opt, u_opt, cost_opt = joint_lq_open_loop(sc)
        np.testing.assert_allclose(x, x_opt, rtol=0, atol=1e-8)
        np.testing.assert_allclose(u, u_opt, rtol=0, atol=1e-8)
        assert summary["cost"] == pytest.approx(cost_opt, rel=1e-9)
    else:
        # Problem 2's action box, read off the trajectory itself.
        c = sc.constraints
        assert np.all(u[:-1] <= c.u_max + 1e-12) and np.all(u[:-1] >= c.u_min - 1e-12)


def test_sigint_stops_everything_and_says_interrupted(tmp_path: Path) -> None:
    run, watcher = launch_watched("run", "example1", "--n", "4", "--period", "0.05", "--out",
                                  str(tmp_path), "--json", run="sigint")
    try:
        # Interrupt a run that is demonstrably stepping (broadcasts seen), not one still starting.
        step = watcher.wait_step(3, 60)
        assert step < 99, "the run finished before it could be interrupted"
        run.proc.send_signal(signal.SIGINT)
        code, out, _ = run.wait(timeout=60)
        assert code == 130
        summary = json.loads(out)
        assert summary["status"] == "interrupted" and summary["interrupted"] is True
        assert json.loads((tmp_path / "summary.json").read_text())["status"] == "interrupted"
        assert run.leftovers() == []
    finally:
        watcher.close()
        run.close()


def test_without_restarts_a_crashed_agent_fails_the_run_and_leaves_nothing_behind(tmp_path: Path) -> None:
    run, watcher = launch_watched("run", "example1", "--n", "4", "--period", "0.05", "--out",
                                  str(tmp_path), "--json", "--restarts", "0", "--on-loss", "fail",
                                  run="crash")
    try:
        step = watcher.wait_step(3, 60)
        assert step < 99, "the run finished before an agent could be killed"
        victim = json.loads((tmp_path / "pids.json").read_text())["agents"]["3"]
        assert victim in run.children()
        os.kill(victim, signal.SIGKILL)
        code, out, _ = run.wait(timeout=60)
        assert code == 1
        summary = json.loads(out)
        assert summary["status"] == "failed" and "agent" in summary["error"]
        assert run.leftovers() == []
    finally:
        watcher.close()
        run.close()


# Floods until its standard input closes (the test closes it once the run has ended), with a
# bound of its own; prints "attacking" after its first full round of puts.
HOSTILE = r"""
import sys, time, select, zenoh, msgpack
from deepteams.common.runtime.bus import make_config
from deepteams.common.wire import State, encode
endpoint, run = sys.argv[1], sys.argv[2]
with zenoh.open(make_config("client", connect=[endpoint])) as s:
    deadline = time.monotonic() + 120.0
    first = True
    while time.monotonic() < deadline:
        s.put(f"deepteams/{run}/agent/1/state", b"\xc1 not msgpack")
        s.put(f"deepteams/{run}/agent/1/state", msgpack.packb([3, 1, 2, 0, 1, 0, [1e308, 1.0]]))
        s.put(f"deepteams/{run}/agent/2/state",  # forged sender
              encode(State(3, 1, 1, 0, x=(9.0, 9.0), contrib=(9.0, 9.0), u_prev=(0.0, 0.0))))
        s.put(f"deepteams/{run}/agent/99/register", b"\x93\x01\x02\x03")
        if first:
            print("attacking", flush=True)
            first = False
        if select.select([sys.stdin], [], [], 0.01)[0] and not sys.stdin.readline():
            break
"""


def _read_line(proc: subprocess.Popen, timeout: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, f"no line from pid {proc.pid} within {timeout} s"
    return proc.stdout.readline().strip()


def test_hostile_messages_are_counted_and_dropped(tmp_path: Path) -> None:
    T = 40
    run, watcher = launch_watched("run", "example1", "--n", "4", "--steps", str(T), "--period",
                                  "0.08", "--out", str(tmp_path), "--json", run="hostile")
    attacker = None
    try:
        watcher.wait_step(1, 60)  # the run is stepping
        endpoint = run.proc.args[run.proc.args.index("--listen") + 1]
        attacker = subprocess.Popen([sys.executable, "-c", HOSTILE, endpoint, "hostile"],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert _read_line(attacker, 30) == "attacking"
        # The flood goes on while the run still has steps to do, until the run has ended.
        at = watcher.step
        assert at < T - 5, f"the attack started only at step {at} of {T}"
        code, out, err = run.wait(timeout=60)
        assert code == 0, err[-2000:]
        summary = json.loads(out)
        assert summary["dropped"] > 0
        ref = simulate(load("example1", overrides={"team.n": 4, "team.T": T}))
        assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    finally:
        watcher.close()
        if attacker is not None:
            attacker.stdin.close()
            try:
                attacker.wait(timeout=20)
            finally:
                if attacker.poll() is None:
                    attacker.kill()
                    attacker.wait(timeout=10)
        run.close()


def test_time_varying_attack_reregisters_and_matches_the_simulator(tmp_path: Path) -> None:
    summary = run_json("run", "attack-timevarying", "--n", "8", "--steps", "70", "--out",
                       str(tmp_path))
    sc = load("attack-timevarying", overrides={"team.n": 8, "team.T": 70})
    ref = simulate(sc)
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["xbar"], ref.xbar, rtol=0, atol=1e-9)
    assert summary["max_violation"] == 0.0
    events = server_report(tmp_path)["events"]
    switches = [e["step"] for e in events if e["kind"] == "reregistered"]
    assert switches == [29, 60]  # 0-based steps of t = 30 and t = 61


def test_time_varying_attack_in_consensus_mode(tmp_path: Path) -> None:
    from deepteams.common.simulate import simulate_informed
    from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

    n, T, K = 6, 70, 4
    summary = run_json("run", "attack-timevarying", "--n", str(n), "--steps", str(T), "--mode",
                       "consensus", "--topology", "ring", "--rounds", str(K), "--out", str(tmp_path))
    sc = load("attack-timevarying", overrides={"team.n": n, "team.T": T})
    topo = build_topology(ConsensusConfig(topology="ring", rounds=K), n, sc.x0, sc.seed)
    twin = simulate_informed(sc, ConsensusEstimator(topo, None))
    with np.load(tmp_path / "trajectory.npz") as f:
        x = f["x"]
    np.testing.assert_allclose(x, twin.x, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(twin.cost, rel=1e-9)
    # Independently of the consensus module: every agent's estimate is W^K of the contributions,
    # with W the Metropolis weights of a ring of 6, each phase with its own factors.
    W = metropolis(ring_adjacency(n))
    np.testing.assert_allclose(topo.W, W, rtol=0, atol=1e-15)
    xhat = np.load(tmp_path / "trajectory.npz")["xhat"]
    WK = np.linalg.matrix_power(W, K)
    for k in range(T):
        alpha = sc.for_phase(sc.phase_index(k)).alpha
        np.testing.assert_allclose(xhat[k], WK @ (alpha[:, None] * x[k]), rtol=0, atol=1e-12)


def test_the_server_keeps_its_router_open_until_the_recorder_has_drained(tmp_path: Path) -> None:
    # The recorder receives through the cloud server's router: whatever that router still holds
    # for it when it closes is lost (at n = 1000 the recorder lags by seconds, and up to a
    # hundred agents' closing Reports were lost that way). Frozen mid-run, the recorder is
    # behind every other process: the server must hold its router open, the agents gone, until
    # the recorder has finished its file.
    T = 40
    run, watcher = launch_watched("run", "example1", "--n", "3", "--steps", str(T), "--period",
                                  "0.05", "--out", str(tmp_path), "--json", run="hold")
    try:
        watcher.wait_step(2, 60)
        pids = json.loads((tmp_path / "pids.json").read_text())
        recorder, server = pids["recorder"], pids["server"]
        agents = set(pids["agents"].values())
        os.kill(recorder, signal.SIGSTOP)
        try:
            assert watcher.step < T - 1, "the run ended before the recorder could be frozen"
            # (Frozen for less than the Zenoh lease, 10 s: its session stays up.)
            wait_for(lambda: not agents & set(run.children()), 8, "every agent to exit")
            assert server in run.children(), "the server closed its router before the recorder drained"
        finally:
            os.kill(recorder, signal.SIGCONT)
        code, out, err = run.wait(timeout=60)
        assert code == 0, err[-2000:]
        summary = json.loads(out)
        assert summary["status"] == "finished"
        assert summary["recording"]["complete"] and summary["recording"]["missing"] == 0
        assert summary["recording"]["router_connected"] is True
        assert_broadcast_traffic(tmp_path, summary, 3, T)
        assert run.leftovers() == []
    finally:
        watcher.close()
        run.close()


def test_a_report_sent_after_the_servers_report_wait_still_reaches_the_recording(tmp_path: Path) -> None:
    # The mechanism behind the 1000-agent runs' missing Reports, with 3 agents: one agent is
    # late with its closing Report (frozen, like an agent that gets no CPU for seconds on 2
    # cores shared by 1000 processes), longer than the server waits for Reports (3 s). The
    # router must stay open for it, and for the recorder, until it has exited.
    T = 30
    run, watcher = launch_watched("run", "example1", "--n", "3", "--steps", str(T), "--period",
                                  "0.05", "--step-timeout", "0.3", "--out", str(tmp_path), "--json",
                                  run="late")
    stopped = threading.Event()
    stop_sub = watcher.session.declare_subscriber(Keys("late").ctl("stop"), lambda _s: stopped.set())
    try:
        watcher.wait_step(T - 8, 60)  # (then frozen for ~6 s: less than the Zenoh lease, 10 s)
        pids = json.loads((tmp_path / "pids.json").read_text())
        victim, server = pids["agents"]["0"], pids["server"]
        os.kill(victim, signal.SIGSTOP)
        try:
            assert stopped.wait(30), "no stop from the server"
            # Past the server's wait for Reports: before the fix its router closed here.
            with pytest.raises(AssertionError):
                wait_for(lambda: server not in run.children(), 4, "the server to exit")
        finally:
            os.kill(victim, signal.SIGCONT)
        code, out, err = run.wait(timeout=60)
        summary = json.loads(out)
        assert summary["agents_reporting"] == 3, err[-2000:]
        rec = summary["recording"]
        assert rec["complete"] and rec["senders_unreported"] == [] and rec["missing"] == 0
        assert rec["router_connected"] is True
        assert run.leftovers() == []
    finally:
        stop_sub.undeclare()
        watcher.close()
        run.close()
