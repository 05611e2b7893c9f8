"""A partition longer than Zenoh's lease (docs/faults.md, "Network partitions"): host B (10
agents) cut off for 6 s with a 3 s lease (``--zenoh-config``, every command), step timeout 1 s.

What is expected: the router on C closes B's sessions when the lease runs out (the server
records ``left`` for each of B's agents); the server waits up to ``--step-timeout`` per step
and then uses their last states (``straggled`` events: which agent, which step; the run never
stops for them); once the link is back Zenoh reconnects B's clients by themselves, B's agents
(silent for longer than their rejoin time) register again, the server repeats its last
broadcast, and they catch up: their plants went on without actuation (u = 0) through the steps
they missed, and they publish those steps' states late, so the server's trajectory, its cost
and the recording are whole. Every command exits 0, the recording is complete (missing 0) and
its history check passes (in this scenario a plant without actuation stays where it is, so the
straggled steps' aggregates are those of the recorded states too). Host A is not disturbed:
its agents never straggle.

The namespaces are made and removed by the test, also when it fails; without ``ip netns``
(iproute2, root) the suite stops before its first test, naming it (tests/conftest.py).
"""

from __future__ import annotations

import json
import signal
import time
from collections import defaultdict

import numpy as np
import pytest
from netns import star
from three_hosts import Team, wait_for

from deepteams.broker.analysis import analyze
from deepteams.common.runtime.views import result_npz

pytestmark = pytest.mark.processes

SCENARIO = "example1-constrained"
N, T = 20, 80
ON_A, ON_B = range(0, 10), range(10, 20)
WATCH_A, WATCH_B = 1, 14  # whose journals say where each host is
LEASE_MS = 3000
CUT_S = 6.0  # host B's link down: longer than the lease (a deliberate, measured fault)
STEP_TIMEOUT_S = 1.0
REJOIN_S = 10.0  # B stepping again at most this long after the link is back (measured: below 2 s)
RUN_S = 90.0

def test_a_host_cut_off_longer_than_the_lease_straggles_then_rejoins(tmp_path) -> None:
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(f"{{ transport: {{ link: {{ tx: {{ lease: {LEASE_MS} }} }} }} }}\n")
    with star("p") as net:
        team = Team(net, tmp_path, SCENARIO, N, T, ON_A, ON_B,
                    broker_args=["--step-timeout", str(STEP_TIMEOUT_S), "--period", "0.05"],
                    zenoh_args=["--zenoh-config", str(cfg)])
        try:
            broker, recorder = team.start_cloud()
            host_a, host_b = team.start_hosts()
            wait_for(lambda: team.step_of(WATCH_B) >= 20, 60, "B at step 20")
            k_cut = team.step_of(WATCH_B)
            t_down = net.link_b.down()
            time.sleep(CUT_S)
            during = team.step_of(WATCH_B), team.step_of(WATCH_A)
            t_up = net.link_b.up()
            back = wait_for(lambda: team.step_of(WATCH_B) > during[0] + 1, REJOIN_S, "host B stepping again")
            print(f"cut at step {k_cut} for {t_up - t_down:.2f} s (B and A then at steps {during}); "
                  f"B stepping again {back:.2f} s after the link was back")
            assert during[1] > during[0] + 1, during  # A's agents went on without B
            deadline = time.monotonic() + RUN_S
            codes = {p.name: p.wait(deadline - time.monotonic()) for p in (host_a, host_b, broker)}
            assert codes == {"host-a": 0, "host-b": 0, "broker": 0}, \
                {p.name: (codes[p.name], p.err()) for p in (host_a, host_b, broker)}
            recorder.proc.send_signal(signal.SIGINT)
            assert recorder.wait(60) == 0, recorder.err()
        finally:
            team.close()

    summary = json.loads((team.out_c / "summary.json").read_text())
    events = summary["server"]["events"]
    assert summary["status"] == "finished" and summary["agents_reporting"] == N, summary
    # B's sessions ended with the lease (their tokens went) and came back (none gone at the end).
    # (An agent's token going after the last step, at step T, is its process ending.)
    left = [(e["agent"], e["step"]) for e in events if e["kind"] == "left"]
    assert {i for i, k in left if k < T} == set(ON_B), left
    assert summary["server"]["gone"] == []
    back = {e["agent"] for e in events if e["kind"] == "back"}  # each one's return, beside its 'left'
    assert back == set(ON_B), back
    # Stragglers: B's agents, each for one run of consecutive steps from the cut on (the state
    # of the step after the cut may still have got through; the step it rejoins in may
    # straggle too, under load). A's agents are not held up by the
    # router closing B's expired sessions (common/runtime/bus.py, ROUTER_RX_THREADS): at most one
    # step each, within the cut (never seen since the router also replaces an inherited lean
    # runtime); with zenoh's default rx threads, or the agents' lean runtime, they straggled
    # through the rest of the cut and some of their sessions expired too.
    straggled: dict[int, list[int]] = defaultdict(list)
    for e in events:
        if e["kind"] == "straggled":
            straggled[e["agent"]].append(e["step"])
    assert set(ON_B) <= set(straggled) <= set(range(N)), straggled
    assert summary["stragglers"] == sum(map(len, straggled.values()))
    for i in ON_B:
        steps = straggled[i]
        assert steps == list(range(steps[0], steps[-1] + 1)) and k_cut <= steps[0] <= k_cut + 2, (i, steps)
        assert len(steps) >= CUT_S / STEP_TIMEOUT_S - 2, (i, steps)  # the cut, a step timeout each
    window = range(min(min(straggled[i]) for i in ON_B), max(max(straggled[i]) for i in ON_B) + 1)
    assert all(len(straggled.get(i, [])) <= 1 and set(straggled.get(i, [])) <= set(window) for i in ON_A), \
        (window, dict(straggled))
    # Each of B's agents went through the steps it missed without actuation (u = 0) and said so.
    with np.load(team.out_c / "trajectory.npz") as z:
        x_server, u_server = z["x"], z["u"]
    for i in range(N):
        with result_npz(team.out_a if i in ON_A else team.out_b, i) as z:
            meta = json.loads(str(z["meta"]))
            assert meta["status"] == "finished" and meta["steps"] == T, meta
            # The server's trajectory is what the plants did, the cut-off steps included.
            assert np.array_equal(z["x"], x_server[:, i]) and np.array_equal(z["u"], u_server[:, i]), i
            unactuated = int((np.abs(z["u"][:-1]).max(axis=1) == 0.0).sum()) - meta["qp_failures"]
            if i in ON_B:
                # The states its plant reached without actuation (u = 0 the step before): one
                # block, its 'lagged'; each of them straggled. Besides them at most two actuated
                # states came late: the one in flight at the cut (lost with the session, sent
                # again on the return) and, under load, that of the step it rejoined in (it
                # acted on the repeated aggregate; its state came after the step timeout).
                # (Allowing only the first failed 2 full suites: straggled 7, lagged 5.)
                # (A failed QP also leaves u = 0: then only the counts.)
                s = straggled[i]
                if meta["qp_failures"] == 0:
                    lag = [int(j) + 1 for j in np.flatnonzero(np.abs(z["u"][:-1]).max(axis=1) == 0.0)]
                    assert lag and lag == list(range(lag[0], lag[-1] + 1)) and len(lag) == meta["lagged"], \
                        (i, lag, meta)
                    assert set(lag) <= set(s) and set(s) - set(lag) <= {lag[0] - 1, lag[-1] + 1}, (i, s, lag)
                else:
                    assert len(s) - 2 <= meta["lagged"] <= len(s), (meta, s)
            assert meta["lagged"] == unactuated, meta
    assert summary["cost"] is not None and summary["states_complete"] is True

    res = analyze(team.mcap)
    print("left", left)
    print("stragglers", dict(straggled), "messages", res["messages"],
          "consistency", res["consistency"]["by_kind"])
    assert res["missing"] == 0 and res["states_missing"] == 0, (res["missing"], res["states_missing"])
    # The history check: every state follows its plant, every contribution its state, nothing
    # missing or recorded twice. An aggregate may differ from that of its step's recorded states
    # only at a step where an agent straggled (its last state was used instead: an agent late
    # but actuated, or one whose state of the cut's step was lost with its session and sent
    # again on its return; a plant without actuation stays put in this scenario).
    by_kind = res["consistency"]["by_kind"]
    assert {k: v for k, v in by_kind.items() if k != "aggregate"} == dict.fromkeys(
        ("contribution", "plant", "duplicate", "missing"), 0), res["consistency"]
    first = res["consistency"]["first"]
    bad_steps = [int(f.split()[2].rstrip(":")) for f in first if f.startswith("aggregate")]
    assert by_kind["aggregate"] <= len(window) and set(bad_steps) <= set(window), (res["consistency"], window)
    assert res["cost"] == pytest.approx(summary["cost"], rel=1e-12)
