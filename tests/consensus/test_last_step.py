"""A peer in the run's last step does not wait out every round for a neighbour that has finished
and left (real Zenoh sessions on loopback, two peers on a path, one thread).

A peer restarted in the last step whose neighbours finish meanwhile ran its R rounds to no one,
each waiting out the round timeout: a consensus run with a kill at its last step ended 50 s late
(R = 10, 5 s each; tests/agents/test_faults.py's late-recorder run took 56 s instead of 8 in
1 of 4 runs). Now, in the last step, a gone neighbour that missed one round's timeout is not
waited for again while it stays gone; its value is its last one, as after a timeout, so the
estimate is the same to the last bit.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.wire import Keys
from deepteams.consensus.node import Node, NodeOptions, node_config
from deepteams.consensus.protocol import ConsensusConfig, build_topology

pytestmark = pytest.mark.processes

R, TIMEOUT, T = 6, 0.3, 5


def _options(endpoints: list[str], i: int) -> NodeOptions:
    topo = build_topology(ConsensusConfig(topology="path", rounds=R), 2, np.zeros((2, 2)))
    sc = load("example1", overrides={"team.n": 2, "team.T": T})
    return NodeOptions(sc, i, "laststep", endpoints, topo, round_timeout=TIMEOUT, start_timeout=20.0)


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
