"""Three hosts as docs/deploy.md deploys them, with faults: a crashed agent and a cut link.

Network namespaces C (``deepteams broker`` and ``deepteams record``), A (agents 0-9) and B
(agents 10-19), A and B each linked to C by its own veth pair limited to 20 Mbit/s (``tbf``),
mutual TLS everywhere, each host's agents started by one ``deepteams agent --ids ... --restarts
3``. Mid-run one agent process on A is killed -9 (its host restarts it from its journal) and
host B's link is down for 4 s (shorter than Zenoh's 10 s lease: the sessions survive, TCP
retransmits what was queued once the link is back, and the server's clock waits). The broker's
``--out`` equals ``deepteams solve`` to 1e-9 and the recorder on C holds a complete recording
(``deepteams analyze``: missing 0, 0 history violations).

The namespaces are made and removed by the test, also when it fails; without ``ip netns``
(iproute2, root) the suite stops before its first test, naming it (tests/conftest.py).
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
from netns import qdisc, star
from three_hosts import Team, wait_for

from deepteams.broker.analysis import analyze
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

SCENARIO = "example1-constrained"
N, T = 20, 120
ON_A, ON_B = range(0, 10), range(10, 20)
CUT_S = 4.0  # host B's link down (a deliberate, measured fault)
STEP_TIMEOUT_S = 15.0  # more than the cut plus TCP's retransmission back-off after it (measured: see below)
RUN_S = 120.0

def test_a_killed_agent_and_a_4s_cut_link_leave_the_three_host_run_exact(tmp_path) -> None:
    with star() as net:
        assert "rate 20Mbit" in qdisc(net.b, net.link_b.dev), qdisc(net.b, net.link_b.dev)
        team = Team(net, tmp_path, SCENARIO, N, T, ON_A, ON_B,
                    broker_args=["--step-timeout", str(STEP_TIMEOUT_S), "--period", "0.05"])
        try:
            broker, recorder = team.start_cloud()
            host_a, host_b = team.start_hosts()
            # Agent 3 on A killed -9 once it is stepping; its host restarts it.
            wait_for(lambda: team.step_of(3) >= 20, 60, "agent 3 at step 20")
            killed = team.agent_pid(3)
            os.kill(killed, signal.SIGKILL)
            # Host B cut off for 4 s a little later, mid-run.
            wait_for(lambda: team.step_of(15) >= 50, 60, "agent 15 at step 50")
            k_cut = team.step_of(15)
            t_down = net.link_b.down()
            time.sleep(CUT_S)
            during = team.step_of(15), team.step_of(5)
            t_up = net.link_b.up()
            back = wait_for(lambda: team.step_of(15) > k_cut + 1, 60, "host B stepping again")
            print(f"cut at step {k_cut}, {t_up - t_down:.2f} s down (agents 15 and 5 at steps {during}); "
                  f"B stepping again {back:.2f} s after up")
            # The team waited for B: nobody stepped on by more than what was in flight at the cut
            # (B's state of the next step, the broadcast answering it).
            assert max(during) <= k_cut + 2, (k_cut, during)
            deadline = time.monotonic() + RUN_S
            codes = {p.name: p.wait(deadline - time.monotonic()) for p in (host_a, host_b, broker)}
            assert codes == {"host-a": 0, "host-b": 0, "broker": 0}, \
                {p.name: (codes[p.name], p.err()) for p in (host_a, host_b, broker)}
            recorder.proc.send_signal(signal.SIGINT)
            assert recorder.wait(60) == 0, recorder.err()
        finally:
            team.close()
        assert team.agent_pid(3) != killed
        assert "10 agents on this host finished (1 restart)" in host_a.out(), host_a.out()

        ref = simulate(team.sc, "decomposed")
        summary = json.loads((team.out_c / "summary.json").read_text())
        print("summary", {k: summary.get(k) for k in ("status", "stragglers", "late", "gone")},
              [e for e in summary.get("server", summary)["events"] if e["kind"] != "joined"][:20])
        assert summary["status"] == "finished" and summary["secure"] is True, summary
        assert summary["stragglers"] == 0 and summary["agents_reporting"] == N
        with np.load(team.out_c / "trajectory.npz") as z:
            for name in ("x", "u", "xbar"):
                np.testing.assert_allclose(z[name], getattr(ref, name), rtol=0, atol=1e-9, err_msg=name)
        res = analyze(team.mcap)
        print("analyze", {k: res.get(k) for k in ("messages", "missing", "states_missing")},
              res["consistency"])
        assert res["missing"] == 0 and res["states_missing"] == 0, res["missing"]
        assert res["consistency"]["violations"] == 0, res["consistency"]
