"""Registration by flooding: every consensus peer holds the cloud server's public parameters, bit for bit."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from tests_agents_procs import run_json, wait_for

from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.runtime.journal import read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import public_of, recording_report
from deepteams.common.structures import structure_of
from deepteams.common.wire import Keys
from deepteams.consensus.node import Node, NodeOptions, node_config
from deepteams.consensus.protocol import ConsensusConfig, build_topology

pytestmark = pytest.mark.processes


@pytest.mark.parametrize(("name", "topology"),
                         [("example1-constrained", "ring"), ("leader-follower", "grid")])
def test_flooded_registration_gives_the_exact_public_parameters(tmp_path: Path, name: str,
                                                                 topology: str) -> None:
    n, T, K = 12, 4, 2
    summary = run_json("run", name, "--n", str(n), "--steps", str(T), "--mode", "consensus",
                       "--topology", topology, "--rounds", str(K), "--out", str(tmp_path))
    assert summary["status"] == "finished"
    sc = load(name, overrides={"team.n": n, "team.T": T})
    st = structure_of(sc)
    want = st.public_of_members([st.member(i, 0) for i in range(n)])
    for i in range(n):
        journaled = public_of(read_journal(RunDir(tmp_path).agent(i)), i, 0)
        np.testing.assert_array_equal(journaled, want)
    # Registration takes the graph's diameter of rounds, not hundreds.
    topo = build_topology(ConsensusConfig(topology=topology, rounds=K), n, sc.x0, seed=sc.seed)
    assert topo.registration_rounds == topo.diameter
    rep = recording_report(tmp_path)
    written = {key: c["written"] for key, c in rep["channels"].items()}
    for i in range(n):
        assert written[f"deepteams/{summary['run']}/agent/{i}/round"] == T * K + topo.diameter


def _flood_on_a_path(n: int, timeout: float) -> tuple[list, list]:
    """The real flood of n peers on a path (real Zenoh sessions on loopback, one thread each).
    Peer 0 is the slow one: it starts its rounds only once peer 1 has given up waiting for its
    round 0, so everything peer 1 learns from it comes after that round's timeout."""
    topo = build_topology(ConsensusConfig(topology="path", rounds=1), n, np.zeros((n, 2)))
    sc = load("example1", overrides={"team.n": n})
    endpoints = free_endpoints(n)
    rng = np.random.default_rng(7)
    entries = [tuple(rng.standard_normal(3).tolist()) for _ in range(n)]
    results: list = [None] * n
    opts = [NodeOptions(sc, i, "flood", endpoints, topo, round_timeout=timeout, start_timeout=20.0)
            for i in range(n)]
    sessions = [zenoh.open(node_config(o)) for o in opts]
    nodes = [Node(o, s) for o, s in zip(opts, sessions, strict=True)]
    tokens = [s.liveliness().declare_token(Keys("flood").alive(i)) for i, s in enumerate(sessions)]

    def peer(i: int) -> None:
        try:
            nodes[i].wait_for_neighbours()
            if i == 0:  # delayed past peer 1's round-0 timeout (an observable event of peer 1)
                wait_for(lambda: nodes[1].late >= 1, 30, "peer 1's round 0 to time out")
            results[i] = nodes[i].flood(-1, entries[i], topo.registration_rounds, n, 3)
        except BaseException as exc:  # reported by the test
            results[i] = exc

    threads = [threading.Thread(target=peer, args=(i,), daemon=True) for i in range(n)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
    finally:
        for node in nodes:
            node.stop = True
            node.inbox.wake()
        for token in tokens:
            token.undeclare()
        for s in sessions:
            s.close()
    return results, entries


# n = 3: peer 1 learns peer 0's entry in its last round, late: only an extra round carries it on.
# n = 5: forwarded in the next round, then learnt behind time all along the path to peer 4.
@pytest.mark.parametrize("n", [3, 5])
def test_entries_learnt_after_their_rounds_timeout_are_still_forwarded(n: int) -> None:
    results, entries = _flood_on_a_path(n, timeout=2.0)
    failed = {i: repr(r) for i, r in enumerate(results) if not isinstance(r, dict)}
    assert not failed, failed
    for i in range(n):  # every peer, the far end included, holds exactly every registration
        assert results[i] == dict(enumerate(entries)), i
