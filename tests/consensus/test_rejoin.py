"""A restarted consensus peer rejoins exactly: it repeats its last step's rounds from its journal
and asks its neighbours for theirs (real Zenoh sessions on loopback, one thread per peer)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.runtime.journal import Journal, read_journal
from deepteams.common.runtime.views import rounds_of
from deepteams.common.wire import Keys, Round, encode
from deepteams.consensus.node import REJOIN, REJOIN_ANSWERS, Node, NodeOptions, node_config
from deepteams.consensus.protocol import ConsensusConfig, build_topology

pytestmark = pytest.mark.processes

K = 2  # rounds per step


def _options(endpoints: list[str], i: int, timeout: float, resume: bool = False) -> NodeOptions:
    topo = build_topology(ConsensusConfig(topology="path", rounds=K), 2, np.zeros((2, 2)))
    sc = load("example1", overrides={"team.n": 2})
    return NodeOptions(sc, i, "rejoin", endpoints, topo, round_timeout=timeout, start_timeout=20.0,
                       resume=resume)


def _run(target, *args) -> tuple[threading.Thread, list]:
    box: list = []

    def body() -> None:
        try:
            box.append(target(*args))
        except BaseException as exc:  # reported by the test
            box.append(exc)

    t = threading.Thread(target=body, daemon=True)
    t.start()
    return t, box


def _scenario(tmp_path: Path, journal: bool, timeout: float) -> dict:
    """Peer 1 does step 0 alone (peer 0 is not listening yet: its rounds reach no one), writes
    its journal and dies; then peer 0 starts its step 0 and peer 1 restarts at step 1, as after
    a kill between its last round of step 0 and its neighbour's receiving it."""
    endpoints = free_endpoints(2)
    keys = Keys("rejoin")
    z0 = {0: np.array([1.0, 2.0]), 1: np.array([5.0, -3.0])}
    z1 = {0: np.array([0.5, 0.5]), 1: np.array([-1.0, 4.0])}
    log = tmp_path / "agent-1.jnl"
    with zenoh.open(node_config(_options(endpoints, 0, timeout))) as s0:
        old = _options(endpoints, 1, 0.2)
        with zenoh.open(node_config(old)) as s1:  # connects to peer 0's listening session
            n1 = Node(old, s1, Journal(log, "rejoin"))
            n1.rounds(0, z0[1], K, np.ones(K))  # peer 0 has no subscription yet: all late
            n1.out.close()
        n0 = Node(_options(endpoints, 0, timeout), s0)
        token0 = s0.liveliness().declare_token(keys.alive(0))
        new = _options(endpoints, 1, timeout, resume=True)
        with zenoh.open(node_config(new)) as s1b:
            n1b = Node(new, s1b)
            token1 = s1b.liveliness().declare_token(keys.alive(1))

            def peer0() -> list[np.ndarray]:
                n0.wait_for_neighbours()
                return [n0.rounds(0, z0[0], K, np.ones(K)), n0.rounds(1, z1[0], K, np.ones(K))]

            def peer1() -> list[np.ndarray]:
                n1b.wait_for_neighbours()
                n1b.rejoin(1, rounds_of(read_journal(log, "rejoin"), keys, 1, 0, K) if journal else None)
                return [n1b.rounds(1, z1[1], K, np.ones(K))]

            (t0, r0), (t1, r1) = _run(peer0), _run(peer1)
            t0.join(timeout=60)
            t1.join(timeout=60)
            assert not t0.is_alive() and not t1.is_alive()
            token1.undeclare()
        token0.undeclare()
    assert not isinstance(r0[0], BaseException), r0
    assert not isinstance(r1[0], BaseException), r1
    return {"late0": n0.late, "late1": n1b.late, "peer0": r0[0], "peer1": r1[0],
            "journal": rounds_of(read_journal(log, "rejoin"), keys, 1, 0, K), "w": (n0.w_ii, n0.w_ij[0])}


def test_without_the_journal_a_neighbour_still_in_the_last_step_waits_out_its_timeout(tmp_path: Path) -> None:
    got = _scenario(tmp_path, journal=False, timeout=1.0)
    assert got["late0"] == K  # peer 0 never got peer 1's rounds of step 0: the fault does harm


def test_a_restarted_peer_repeats_its_last_steps_rounds_and_both_go_on_exactly(tmp_path: Path) -> None:
    got = _scenario(tmp_path, journal=True, timeout=20.0)
    assert got["late0"] == 0 and got["late1"] == 0
    w_ii, w_ij = got["w"]
    z = np.array([1.0, 2.0])
    for zb in got["journal"]:  # peer 0's step 0 from peer 1's journaled rounds, bit for bit
        z = w_ii * z + w_ij * np.array(zb)
    np.testing.assert_array_equal(got["peer0"][0], z)
    np.testing.assert_array_equal(got["peer0"][1], got["peer1"][0])  # step 1 together: the same


def test_rejoin_requests_are_answered_a_bounded_number_of_times_and_malformed_ones_dropped() -> None:
    endpoints = free_endpoints(2)
    opts = _options(endpoints, 0, 1.0)
    conf = node_config(opts)
    conf.insert_json5("connect/endpoints", "[]")  # alone: its puts go nowhere
    with zenoh.open(conf) as s:
        node = Node(opts, s)
        node.step = 3
        node.sent = {(3, 0): [(1.0, 1.0)], (3, 1): [(2.0, 2.0)]}

        def request(r: int = REJOIN, z: tuple[float, ...] = (), step: int = 3) -> None:
            node._round(1, encode(Round(1, step, 1, 0, round=r, z=z)))

        before = node.out.messages
        for _ in range(REJOIN_ANSWERS + 5):
            request()
        assert node.out.messages - before == 2 * REJOIN_ANSWERS  # each answer: this step's 2 rounds
        assert node.dropped == 5
        node.step = 4  # a new step: answered again
        request()
        assert node.out.messages - before == 2 * (REJOIN_ANSWERS + 1)
        for bad in (dict(r=-2), dict(z=(1.0,))):
            request(**bad)
        assert node.dropped == 7 and node.out.messages - before == 2 * (REJOIN_ANSWERS + 1)
