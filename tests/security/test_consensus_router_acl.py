"""The access control of ``deepteams broker --mode consensus --certs``: the router forwards to a
peer its neighbours' rounds only, and nobody speaks for another.

Real sessions (zenoh_node.py, one process each) over mutual TLS on loopback, a ring of 6: peer 2
(neighbours 1 and 3) subscribes to the rounds of 1, 3 and 5. Peer 1 sends its own rounds and
forges 3's; peer 5 (no neighbour of 2) sends its own. Defended, peer 2 gets 1's rounds and
nothing else; without the access control (the same sequence) it gets the forged and the
foreign rounds too: the check can fail. Ordering as in test_mtls_acl.py: a sentinel on the same
links follows the forbidden puts.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from sessions import STEP_S, Node

from deepteams.agents.cli import main
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.security import consensus_router_access_control, tls_endpoint

pytestmark = pytest.mark.processes

RUN = "sec2"
ROOT = f"deepteams/{RUN}"
N = 6
RING = {i: [(i - 1) % N, (i + 1) % N] for i in range(N)}


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sec") / "certs"
    assert main(["certs", str(d), "--n", str(N)]) == 0
    return d


def _client(certs: Path, ep: str, i: int) -> Node:
    return Node(mode="client", connect=[ep], certs=str(certs), role=f"agent-{i}")


@pytest.mark.parametrize("acl", [True, False], ids=["defended", "undefended"])
def test_the_consensus_router_forwards_only_a_neighbours_own_rounds(certs, acl: bool) -> None:
    ep = tls_endpoint(free_endpoints(1)[0])
    router = Node(mode="router", listen=[ep], certs=str(certs), role="server",
                  acl=consensus_router_access_control(RUN, RING) if acl else None)
    with router, _client(certs, ep, 2) as me, _client(certs, ep, 1) as nbr, _client(certs, ep, 5) as far:
        for node in (router, me, nbr, far):
            assert node.opened().startswith("OPEN"), node.lines
        for j in (1, 3, 5):
            me.send(f"sub {ROOT}/agent/{j}/round")
        mine, forged, foreign = (f"{ROOT}/agent/{j}/round" for j in (1, 3, 5))
        for k in range(40):  # until the subscriptions have propagated: 1's round arrives
            far.send(f"put {foreign} far{k}")
            nbr.send(f"put {forged} attack{k}")
            nbr.send(f"put {mine} ok{k}")
            if me.wait_new(lambda s: s.startswith(f"GOT {mine} "), 0.25) or me.got(mine):
                break
        else:
            pytest.fail(f"no round of agent 1 reached agent 2 in 40 tries: {me.lines}")
        far.send(f"put {foreign} final")
        nbr.send(f"put {forged} final")
        nbr.send(f"put {mine} final")
        assert me.expect(lambda s: s == f"GOT {mine} final", STEP_S), me.lines
        wait = 0 if acl else STEP_S  # undefended: bounded waits for what must then arrive
        got_forged = me.expect(lambda s: s == f"GOT {forged} final", wait) is not None
        got_foreign = me.expect(lambda s: s == f"GOT {foreign} final", wait) is not None
    assert got_forged == (not acl) and got_foreign == (not acl), me.lines
    if acl:
        assert not me.got(forged) and not me.got(foreign), me.lines
