"""A peer in the run's last step does not wait out every round for a neighbour that has finished
and left (real Zenoh sessions on loopback, two peers on a path, one thread).

A peer restarted in the last step whose neighbours finish meanwhile ran its R rounds to no one,
each waiting out the round timeout: a consensus run with a kill at its last step ended 50 s late
(R = 10, 5 s each; tests/agents/test_faults.py's late-recorder run took 56 s instead of 8 in
1 of 4 runs). Now, in the last step, a gone neighbour that missed one round's timeout is waited
for one round timeout more in all, not one per round; its value is then its last one, as after a
timeout, so the estimate is the same to the last bit. One that comes back within that grace (a
restart) is waited for as without the rule: the estimate is the one waiting gives (without the
grace, its later rounds took its last value instead). The rounds after are armed for the
neighbours still there, so they end when those answer, not on the 0.25 s poll.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.wire import Keys
from deepteams.common.wire.codec import decode_round, encode_round
from deepteams.consensus.node import Node, NodeOptions, node_config
from deepteams.consensus.protocol import ConsensusConfig, build_topology

pytestmark = pytest.mark.processes

R, TIMEOUT, T = 6, 0.3, 5


def _options(endpoints: list[str], i: int, n: int = 2, rounds: int = R) -> NodeOptions:
    topo = build_topology(ConsensusConfig(topology="path", rounds=rounds), n, np.zeros((n, 2)))
    sc = load("example1", overrides={"team.n": n, "team.T": T})
    return NodeOptions(sc, i, "laststep", endpoints, topo, round_timeout=TIMEOUT, start_timeout=20.0)


def _wait_until(cond, what: str, node: Node | None = None, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        if node is not None:
            node.pump(0.05)
        else:
            time.sleep(0.01)


def _rounds_after_the_neighbour_left(last_step: bool) -> tuple[np.ndarray, int, int]:
    """Peer 0 sees peer 1, which then leaves; peer 0's rounds of step T - 1: (z, late, timeouts)."""
    endpoints = free_endpoints(2)
    keys = Keys("laststep")
    with zenoh.open(node_config(_options(endpoints, 0))) as s0:
        n0 = Node(_options(endpoints, 0), s0)
        token0 = s0.liveliness().declare_token(keys.alive(0))
        with zenoh.open(node_config(_options(endpoints, 1))) as s1:
            token1 = s1.liveliness().declare_token(keys.alive(1))
            n0.wait_for_neighbours()
            token1.undeclare()
        deadline = time.monotonic() + 20.0
        while 1 not in n0.gone:  # its token's removal has reached peer 0
            assert time.monotonic() < deadline, "peer 1's departure never reached peer 0"
            n0.pump(0.05)
        z = n0.rounds(T - 1, np.array([1.0, -2.0]), R, np.ones(R), last_step=last_step)
        token0.undeclare()
        n0.out.close()
    return z, n0.late, n0.timeouts


def test_a_gone_neighbour_is_waited_for_once_in_the_last_step_with_the_same_estimate() -> None:
    z_before, late_before, waited_before = _rounds_after_the_neighbour_left(last_step=False)
    assert waited_before == R and late_before == R  # the harm: every round waits out its timeout
    z, late, waited = _rounds_after_the_neighbour_left(last_step=True)
    assert waited == 1 and late == R  # one timeout, then no more waiting for the gone neighbour
    assert np.array_equal(z, z_before)  # its last value in every round, as after each timeout


def _rounds_with_the_neighbour_back(last_step: bool) -> np.ndarray:
    """Peer 1 leaves (its token), then, once peer 0 has waited out one round timeout for it,
    comes back (a restart) and sends its rounds of step T - 1; peer 0's estimate."""
    endpoints = free_endpoints(2)
    keys = Keys("laststep")
    with zenoh.open(node_config(_options(endpoints, 0))) as s0, \
            zenoh.open(node_config(_options(endpoints, 1))) as s1:
        n0 = Node(_options(endpoints, 0), s0)
        token0 = s0.liveliness().declare_token(keys.alive(0))
        token1 = s1.liveliness().declare_token(keys.alive(1))
        n0.wait_for_neighbours()
        token1.undeclare()
        _wait_until(lambda: 1 in n0.gone, "peer 1's departure never reached peer 0", n0)

        def restarted() -> None:
            _wait_until(lambda: n0.timeouts >= 1, "peer 0 never waited out a round for peer 1")
            back = s1.liveliness().declare_token(keys.alive(1))
            for r in range(R):
                s1.put(keys.round(1), encode_round(1, T - 1, 100 + r, time.time_ns(), r, (5.0, 7.0 + r)))
            back.undeclare()

        helper = threading.Thread(target=restarted)
        helper.start()
        try:
            z = n0.rounds(T - 1, np.array([1.0, -2.0]), R, np.ones(R), last_step=last_step)
        finally:
            helper.join(timeout=30.0)
        token0.undeclare()
        n0.out.close()
    return z


def test_a_neighbour_back_within_the_grace_is_waited_for_as_without_the_rule() -> None:
    waited = _rounds_with_the_neighbour_back(last_step=False)
    z = _rounds_with_the_neighbour_back(last_step=True)
    assert np.array_equal(z, waited)
    gone, _, _ = _rounds_after_the_neighbour_left(last_step=True)
    assert not np.array_equal(z, gone)  # its rounds were taken, not its last value


def test_after_the_grace_the_rounds_end_when_the_neighbours_still_there_answer() -> None:
    """Path 0 - 1 - 2, peer 1 in the last step: 2 gone, 0 answering each of 1's rounds when it
    comes. Before, every round after the grace was armed for both and ended on the poll."""
    rounds = 12
    endpoints = free_endpoints(3)
    keys = Keys("laststep")
    with zenoh.open(node_config(_options(endpoints, 1, 3, rounds))) as s1, \
            zenoh.open(node_config(_options(endpoints, 0, 3, rounds))) as s0, \
            zenoh.open(node_config(_options(endpoints, 2, 3, rounds))) as s2:
        n1 = Node(_options(endpoints, 1, 3, rounds), s1)

        def echo(sample: zenoh.Sample) -> None:  # peer 0: its round r once it has 1's
            step, r, _ = decode_round(sample.payload.to_bytes(), 1)
            s0.put(keys.round(0), encode_round(0, step, 1000 + r, time.time_ns(), r, (0.0, 0.0)))

        sub = s0.declare_subscriber(keys.round(1), echo)  # before its token: in place once seen
        tokens = [s.liveliness().declare_token(keys.alive(i)) for i, s in ((0, s0), (1, s1), (2, s2))]
        n1.wait_for_neighbours()
        tokens[2].undeclare()
        _wait_until(lambda: 2 in n1.gone, "peer 2's departure never reached peer 1", n1)
        n1.rounds(T - 1, np.array([1.0, -2.0]), rounds, np.ones(rounds), last_step=True)
        sub.undeclare()
        tokens[0].undeclare()
        tokens[1].undeclare()
        n1.out.close()
    assert n1.timeouts == 1 and n1.late == rounds
    # Round 0 and the grace (a timeout each, 0.3 s) end on the poll at most twice each; each
    # round before the change did at least once.
    assert n1.polls <= 4, n1.polls
