"""Faults over real processes: crashed agents restart and the run stays exact; stops are stops."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_runtime import launch_watched
from tests_agents_procs import run_json  # noqa: F401  (see conftest)

from deepteams.agents.summary import server_report
from deepteams.broker.analysis import analyze
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import make_config
from deepteams.common.runtime.views import result_npz
from deepteams.common.simulate import simulate
from deepteams.common.wire import CLOUD, Control, Keys, encode

pytestmark = pytest.mark.processes

N, T = 8, 30


def _reference(name: str):
    return simulate(load(name, overrides={"team.n": N, "team.T": T}))


@pytest.mark.parametrize("name", ["example1-constrained", "leader-follower"])
def test_killed_agents_are_restarted_and_the_run_is_the_fault_free_one(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--n", str(N), "--steps", str(T), "--out", str(tmp_path),
                       "--nemesis", "seed=2,kill-agents=3")
    assert summary["status"] == "finished", summary.get("error")
    killed = {e["agent"]: e["pid"] for e in summary["nemesis"] if e["action"] == "kill"}
    assert len(killed) == 3
    kill_step = {e["agent"]: e["step"] for e in summary["nemesis"] if e["action"] == "kill"}
    crashes = [f for f in summary["faults"] if f["kind"] == "agent crash"]
    assert sorted(f["who"] for f in crashes) == sorted(f"agent {i}" for i in killed)
    for f in crashes:
        assert f["action"] == "restarted" and f["exit_code"] == -signal.SIGKILL
        # Timed from the nemesis's own kill (not unknown), found at a report no later than it,
        # and closed: the restarted agent reported again.
        agent = int(f["who"].removeprefix("agent "))
        assert f["detected_after_s"] is not None and f["step"] <= kill_step[agent], (f, kill_step)
        assert f["recovered_after_s"] is not None
    # pids.json holds the restarted processes, not the killed ones.
    pids = json.loads((tmp_path / "pids.json").read_text())
    assert set(pids["agents"]) == {str(i) for i in range(N)} and "server" in pids and "recorder" in pids
    assert all(pids["agents"][str(i)] != pid for i, pid in killed.items())
    ref = _reference(name)
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["u"], ref.u, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    assert summary["recording"]["complete"] and summary["recording"]["missing"] == 0
    res = analyze(tmp_path)
    assert res["consistency"]["violations"] == 0, res["consistency"]
    assert res["cost"] == pytest.approx(ref.cost, rel=1e-9)


def test_agents_killed_at_the_last_step_finish_the_run_exactly(tmp_path: Path) -> None:
    """A restart after the agent reported the last step's state has nothing left to act on: it
    writes its result (u_T = 0) and its Report, instead of failing on a server that is done."""
    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", str(T), "--out",
                       str(tmp_path), "--no-record", "--nemesis",
                       f"kill-agent=1@{T - 1},kill-agent=4@{T - 1},kill-agent=6@{T - 2}")
    assert summary["status"] == "finished", summary.get("error")
    assert len([f for f in summary["faults"] if f["kind"] == "agent crash"]) == 3
    ref = _reference("example1-constrained")
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_array_equal(f["x"], ref.x)
        np.testing.assert_array_equal(f["u"], ref.u)


def test_the_same_kills_without_restarts_fail_the_run(tmp_path: Path) -> None:
    """The fault does harm without the defence: the run is lost."""
    from tests_agents_procs import Forked

    run = Forked("run", "example1-constrained", "--n", str(N), "--steps", str(T), "--out", str(tmp_path),
                   "--nemesis", "seed=2,kill-agents=3", "--restarts", "0", "--on-loss", "fail", "--json",
                   "--no-record")
    try:
        code, out, _ = run.wait(120)
        summary = json.loads(out)
        assert code == 1 and summary["status"] == "failed" and summary["cost"] is None
        assert "exited with code -9" in summary["error"]
    finally:
        run.close()


def test_a_stop_message_mid_run_is_stopped_and_exits_nonzero(tmp_path: Path) -> None:
    """A ctl/stop mid-run used to end in 'finished', exit 0, cost null."""
    run, watcher = launch_watched("run", "example1", "--n", "4", "--steps", "400", "--period", "0.05",
                                  "--out", str(tmp_path), "--json", "--no-record", run="stopped")
    try:
        watcher.wait_step(3, 60)
        key = Keys("stopped").ctl("stop")
        with zenoh.open(make_config("client", connect=[watcher.endpoint])) as s:
            s.put(key, encode(Control(CLOUD, -1, 1, 0, reason="operator")))
        code, out, _ = run.wait(120)
        summary = json.loads(out)
        assert code == 1 and summary["status"] == "stopped", summary["status"]
        assert any(k.startswith("stopped") for k in summary["agent_status"])
    finally:
        watcher.close()
        run.close()


@pytest.mark.parametrize(("steps", "kills", "nemesis", "record"), [
    (T, 2, "seed=2,kill-agents=2", True),
    # Six of eight, no recorder (the fastest restarts): neighbours killed a step apart, each
    # restart needing the rounds the other's killed process had sent (consensus/journal.py);
    # before it, 2 of 2 runs of these seeds here had 30-33 late rounds, and 6 of 25 seeds.
    (40, 4, "seed=23,kill-agents=6", False),
    (40, 4, "seed=6,kill-agents=6", False),
])
def test_killed_consensus_peers_are_restarted_and_rejoin_their_neighbours_exactly(
        steps: int, kills: int, nemesis: str, record: bool, tmp_path: Path) -> None:
    from deepteams.common.simulate import simulate_informed
    from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

    K = 6
    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", str(steps),
                       "--mode", "consensus", "--topology", "ring", "--rounds", str(K),
                       "--out", str(tmp_path),
                       # The neighbours wait for a restarted peer up to the round timeout: 20 s,
                       # not 5, so that a restart slowed by a loaded machine still makes it.
                       "--round-timeout", "20", "--nemesis", nemesis, *([] if record else ["--no-record"]))
    assert summary["status"] == "finished", summary.get("error")
    crashes = [f for f in summary["faults"] if f["kind"] == "agent crash"]
    killed = [e for e in summary["nemesis"] if e["action"] == "kill"]  # (some may find it done)
    assert len(crashes) == len(killed) >= kills
    assert all(f["recovered_after_s"] is not None for f in crashes)
    assert summary["stragglers"] == 0  # the neighbours waited for the restart and repeated their rounds
    sc = load("example1-constrained", overrides={"team.n": N, "team.T": steps})
    topo = build_topology(ConsensusConfig(topology="ring", rounds=K), N, sc.x0, sc.seed)
    twin = simulate_informed(sc, ConsensusEstimator(topo, None))
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], twin.x, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(twin.cost, rel=1e-9)


def test_a_hung_agent_is_stepped_over_and_rejoins_at_the_current_step(tmp_path: Path) -> None:
    """SIGSTOP for 2 s: the server uses its last state after the step timeout, and once it
    runs again it rejoins where the team is (it used to wait out its idle timeout and fail)."""
    summary = run_json("run", "example1-constrained", "--n", "6", "--steps", "60", "--period", "0.05",
                       "--step-timeout", "0.3", "--nemesis", "pause-agent=2@10:2", "--out", str(tmp_path),
                       "--no-record")
    assert summary["status"] == "finished" and summary["agent_status"] == {"finished": 6}
    late = [f for f in summary["faults"] if f["kind"] == "agent late"]
    assert late and {f["who"] for f in late} == {"agent 2"} and min(f["step"] for f in late) >= 10
    with result_npz(tmp_path, 2) as z:
        meta = json.loads(str(z["meta"]))
        # It acted on every broadcast it had missed (queued while stopped) or, where one was
        # lost, stepped its plant without actuation (lagged): either way a whole trajectory.
        assert meta["status"] == "finished" and meta["steps"] == 60 and np.isfinite(z["x"]).all()
        # The steps counted lagged are exactly those it went through without actuation (u = 0;
        # every real action of this scenario is nonzero, and u_T = 0 is not a lag).
        unactuated = int((np.abs(z["u"][:-1]).max(axis=1) == 0.0).sum())
        assert meta["lagged"] == unactuated - meta["qp_failures"], meta


def test_a_killed_server_is_restarted_and_resumes_where_the_agents_are(tmp_path: Path) -> None:
    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", str(T), "--period", "0.05",
                       "--out", str(tmp_path), "--nemesis", "kill-server@12", "--no-record")
    assert summary["status"] == "finished", summary.get("error")
    (crash,) = [f for f in summary["faults"] if f["kind"] == "server crash"]
    assert crash["action"] == "restarted" and crash["recovered_after_s"] is not None
    pids = json.loads((tmp_path / "pids.json").read_text())
    killed = [e["pid"] for e in summary["nemesis"]]
    assert pids["server"] not in killed
    ref = _reference("example1-constrained")
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    events = server_report(tmp_path)["events"]
    assert any(e["kind"] == "resumed" and e["step"] >= 11 for e in events)


def test_what_an_agent_published_while_no_recorder_listened_survives_its_kill(tmp_path: Path) -> None:
    """The recorder down for 10-18 steps and an agent killed in that window or just after (this
    seed kills agent 6 at step 55-59, the recorder at 40): before the agents kept what they
    published on disk (its journal: common/runtime), this run missed 17-20 of that agent's states in 5 of
    9 runs here (7 of 7 under load; the window's width varies with the machine's load)."""
    n, steps = 20, 60
    summary = run_json("run", "example1-constrained", "--n", str(n), "--steps", str(steps),
                       "--out", str(tmp_path),
                       "--nemesis", "seed=6,kill-agents=5,kill-server@20,kill-recorder@40")
    assert summary["status"] == "finished", summary.get("error")
    assert any(f["kind"] == "recorder crash" for f in summary["faults"])
    assert summary["recording"]["missing"] == 0, summary["recording"]
    res = analyze(tmp_path)
    assert res["states_missing"] == 0 and res["missing"] == 0
    assert res["consistency"]["violations"] == 0, res["consistency"]["first"]
    ref = simulate(load("example1-constrained", overrides={"team.n": n, "team.T": steps}))
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)


def test_a_killed_recorder_is_restarted_into_a_new_segment_and_every_loss_is_counted(tmp_path: Path) -> None:
    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", str(T), "--period", "0.05",
                       "--out", str(tmp_path), "--nemesis", "kill-recorder@10")
    assert summary["status"] == "finished"
    (crash,) = [f for f in summary["faults"] if f["kind"] == "recorder crash"]
    assert crash["segment"]["recovered"] and crash["recovered_after_s"] is not None
    rec = summary["recording"]
    assert rec["segments"] == [str(tmp_path / "run.mcap"), str(tmp_path / "run.1.mcap")]
    res = analyze(tmp_path)  # both segments, against the senders' own counts
    assert rec["missing"] == res["missing"] and rec["published"] == sum(res["published"].values())
    assert rec["complete"] == (res["missing"] == 0)
    # Losses are gaps, never wrong data: what the segments hold is consistent, and a state
    # missing from them is counted as missing against its sender's report.
    assert res["consistency"]["by_kind"]["plant"] == res["consistency"]["by_kind"]["aggregate"] == 0
    assert res["consistency"]["by_kind"]["duplicate"] == 0
    assert (res["states_missing"] > 0) <= (rec["missing"] > 0)


RESTART_AFTER_THE_END = r"""
import json, sys
from pathlib import Path
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.model.scenario import load
from deepteams.consensus.node import NodeOptions, run_node
from deepteams.consensus.protocol import ConsensusConfig, build_topology

out, run, n, T = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sc = load("example1-constrained", overrides={"team.n": n, "team.T": T})
topo = build_topology(ConsensusConfig(topology="ring", rounds=6), n, sc.x0, sc.seed)
code = run_node(NodeOptions(sc, 3, run, free_endpoints(n), topo, out=out, resume=True,
                            round_timeout=2.0, start_timeout=30.0))
print(json.dumps({"code": code}))
"""


def test_a_consensus_peer_restarted_after_the_last_step_finishes_without_its_departed_neighbours(
        tmp_path: Path) -> None:
    """Killed after its last step (its neighbours finished and gone): before, the restart waited
    for them for the start timeout, failed, overwrote its result with steps 0, and after its
    restarts failed the run (seen with a nemesis kill that fired at the run's end)."""
    import subprocess
    import sys

    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", "20", "--mode", "consensus",
                       "--topology", "ring", "--rounds", "6", "--no-record", "--out", str(tmp_path))
    with result_npz(tmp_path, 3) as z:
        x_before = z["x"].copy()
    proc = subprocess.run([sys.executable, "-c", RESTART_AFTER_THE_END, str(tmp_path), summary["run"],
                           str(N), "20"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    # Done after a round timeout with nobody back: waiting out the start timeout instead ends
    # in "failed: neighbours ... never appeared" and exit code 1 (the path this run must not take).
    assert got["code"] == 0, got
    with result_npz(tmp_path, 3) as z:
        meta = json.loads(str(z["meta"]))
        assert meta["status"] == "finished" and meta["steps"] == 20
        np.testing.assert_array_equal(z["x"], x_before)


def test_a_consensus_recorder_restarted_late_in_a_short_run_still_records_all_of_it(tmp_path: Path) -> None:
    """The recorder killed at step 30 of 60 is back only after the peers have finished and left
    (they exit right after their Reports): nobody answers its history query. Before the recorder
    took what they published from their sent logs at its end, 3 of 4 such runs here recorded half
    the run and no Report; the others had the kills at steps 56-60 slow the run down enough."""
    summary = run_json("run", "example1-constrained", "--n", "20", "--mode", "consensus",
                       "--topology", "ring", "--rounds", "10", "--steps", "60", "--out", str(tmp_path),
                       "--nemesis", "seed=4,kill-agents=3,kill-recorder@30")
    assert summary["status"] == "finished", summary.get("error")
    rec = summary["recording"]
    assert rec["missing"] == 0 and rec["unreported"] == 0 and rec["published"] == rec["written"] > 0, rec
    res = analyze(tmp_path)
    assert res["states_missing"] == 0 and res["consistency"]["violations"] == 0, res["consistency"]["first"]
