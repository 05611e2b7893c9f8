"""Mutual TLS and access control on real Zenoh sessions over loopback, with real certificates.

Each session lives in its own process (zenoh_node.py, driven over stdin/stdout), opened there
and closed with ``with``. No fixed sleep synchronises anything: every wait is for a line the
other side prints, bounded by a deadline.

To show that a message was *not* delivered, the attacker sends it and then, on the same link,
a message it is allowed to send (a sentinel). Zenoh delivers one link's messages in order, so
once the sentinel is in, the forbidden message would be in too. The same sequence with access
control off delivers the forbidden message before the sentinel: the check can fail.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import pytest
from sessions import FAIL_CONNECT_MS, STEP_S, Node

from deepteams.agents.cli import main
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.security import peer_access_control, router_access_control, tls_endpoint

pytestmark = pytest.mark.processes

RUN = "sec1"
ROOT = f"deepteams/{RUN}"
N = 6


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sec") / "certs"
    assert main(["certs", str(d), "--n", str(N)]) == 0
    return d


@pytest.fixture(scope="module")
def other_certs(tmp_path_factory) -> Path:
    """A second CA: certificates with the right names that the run does not trust."""
    d = tmp_path_factory.mktemp("sec") / "other"
    assert main(["certs", str(d), "--n", str(N)]) == 0
    return d


def _endpoints(count: int) -> list[str]:
    return [tls_endpoint(e) for e in free_endpoints(count)]


def _router(certs: Path, endpoint: str, *, acl: bool, extra_listen: list[str] | None = None) -> Node:
    return Node(mode="router", listen=[endpoint, *(extra_listen or [])], certs=str(certs),
                role="server", acl=router_access_control(RUN, N) if acl else None)


def _sentinel(sender: Node, receivers: list[Node], forbidden: list[str], allowed: str,
              tries: int = 40) -> None:
    """Send each ``forbidden`` put then an ``allowed`` one, until every receiver has the latter.

    The first rounds may race the subscriptions' propagation; after one sentinel is through,
    a final round (``final``) is sent and awaited, so its forbidden puts had every chance.
    """
    for k in range(tries):
        for key in forbidden:
            sender.send(f"put {key} attack{k}")
        sender.send(f"put {allowed} ok{k}")
        if all(r.wait_new(lambda s: s.startswith(f"GOT {allowed} "), 0.25) or r.got(allowed)
               for r in receivers):
            break
    else:
        pytest.fail(f"no sentinel on {allowed} arrived in {tries} rounds")
    for key in forbidden:
        sender.send(f"put {key} final")
    sender.send(f"put {allowed} final")
    for r in receivers:
        assert r.expect(lambda s: s == f"GOT {allowed} final", STEP_S), r.lines


def test_mtls_router_and_agent_exchange_on_their_keys(certs) -> None:
    (ep,) = _endpoints(1)
    with _router(certs, ep, acl=True) as server:
        assert server.opened().startswith("OPEN")
        server.send(f"sub {ROOT}/agent/*/state")
        server.send(f"lsub {ROOT}/alive/*")
        with Node(mode="client", connect=[ep], certs=str(certs), role="agent-3") as agent:
            assert agent.opened().startswith("OPEN")
            agent.send(f"sub {ROOT}/cloud/**")
            agent.send(f"token {ROOT}/alive/3")
            assert server.expect(lambda s: s == f"ALIVE {ROOT}/alive/3", STEP_S), server.lines
            for k in range(40):  # bounded: the router may learn of the subscription a bit later
                agent.send(f"pput {ROOT}/agent/3/state s{k}")
                if server.wait_new(lambda s: s.startswith(f"GOT {ROOT}/agent/3/state "), 0.25):
                    break
            assert server.got(f"{ROOT}/agent/3/state")
            for k in range(40):
                server.send(f"put {ROOT}/cloud/params p{k}")
                if agent.wait_new(lambda s: s.startswith(f"GOT {ROOT}/cloud/params "), 0.25):
                    break
            assert agent.got(f"{ROOT}/cloud/params")


@pytest.mark.parametrize("acl", [True, False], ids=["defended", "undefended"])
def test_agent_3_cannot_speak_for_agent_4(certs, acl: bool) -> None:
    """agent-3's certificate, agent 4's keys: dropped by the router's ACL, delivered without it."""
    (ep,) = _endpoints(1)
    attack = [f"{ROOT}/agent/4/state", f"{ROOT}/agent/4/register", f"{ROOT}/cloud/params",
              f"{ROOT}/ctl/stop"]
    with _router(certs, ep, acl=acl) as server:
        assert server.opened().startswith("OPEN")
        for key in ("agent/*/state", "agent/*/register", "cloud/params", "ctl/stop"):
            server.send(f"sub {ROOT}/{key}")
        server.send(f"lsub {ROOT}/alive/*")
        with (Node(mode="client", connect=[ep], certs=str(certs), role="recorder") as recorder,
              Node(mode="client", connect=[ep], certs=str(certs), role="agent-5") as victim):
            assert recorder.opened().startswith("OPEN") and victim.opened().startswith("OPEN")
            recorder.send(f"sub {ROOT}/**")
            recorder.send(f"lsub {ROOT}/alive/*")
            victim.send(f"sub {ROOT}/cloud/**")
            victim.send(f"sub {ROOT}/ctl/**")
            with Node(mode="client", connect=[ep], certs=str(certs), role="agent-3") as attacker:
                assert attacker.opened().startswith("OPEN")
                attacker.send(f"token {ROOT}/alive/4")  # a fake liveliness token first ...
                attacker.send(f"token {ROOT}/alive/3")  # ... then its own, on the same link
                for node in (server, recorder):
                    assert node.expect(lambda s: s == f"ALIVE {ROOT}/alive/3", STEP_S), node.lines
                listed: set[str] = set()
                for _ in range(3):  # a loaded machine's query once ended before any reply came
                    recorder.send(f"lget {ROOT}/alive/*")  # the recorder's start-up query
                    recorder.wait_new(lambda s: s == f"LREPLY {ROOT}/alive/3", STEP_S)  # bounded
                    listed = {s.split()[1] for s in recorder.lines if s.startswith("LREPLY ")}
                    if f"{ROOT}/alive/3" in listed:
                        break
                assert f"{ROOT}/alive/3" in listed, recorder.lines
                _sentinel(attacker, [server, recorder], attack, f"{ROOT}/agent/3/state")
                # The agent-5 process must see the server's params but not the forgeries.
                for k in range(40):
                    server.send(f"put {ROOT}/cloud/params genuine{k}")
                    if victim.wait_new(lambda s: s.startswith(f"GOT {ROOT}/cloud/params genuine"),
                                       0.25):
                        break
                assert victim.got(f"{ROOT}/cloud/params")
                if not acl:  # undefended, the forged stop reaches the victim: wait for it (bounded)
                    victim.expect(lambda s: s == f"GOT {ROOT}/ctl/stop final", STEP_S)
            forged = {k: [n.got(k, "final") for n in (server, recorder)] for k in attack}
            forged_victim = [victim.got(f"{ROOT}/cloud/params", "final"),
                             victim.got(f"{ROOT}/ctl/stop", "final")]
            fake_token = [n.expect(lambda s: s == f"ALIVE {ROOT}/alive/4", 0) is not None
                          for n in (server, recorder)]
    if acl:
        assert not any(v for vs in forged.values() for v in vs), forged
        assert not any(forged_victim) and not any(fake_token)
        assert f"{ROOT}/alive/4" not in listed
    else:  # the same attack, undefended, reaches everyone: the test above can fail
        assert all(v for vs in forged.values() for v in vs), forged
        assert all(forged_victim) and all(fake_token)
        assert f"{ROOT}/alive/4" in listed


def test_a_subscription_wider_than_allowed_gets_nothing(certs) -> None:
    """agent-3 may subscribe to cloud/** and ctl/**; a subscription to the whole run is denied
    outright (not narrowed): params put before a ctl sample on the same link never arrive."""
    (ep,) = _endpoints(1)
    with _router(certs, ep, acl=True) as server:
        assert server.opened().startswith("OPEN")
        with Node(mode="client", connect=[ep], certs=str(certs), role="agent-3") as spy:
            assert spy.opened().startswith("OPEN")
            spy.send(f"sub {ROOT}/**")
            spy.send(f"sub {ROOT}/ctl/**")
            for k in range(40):
                server.send(f"put {ROOT}/cloud/params p{k}")
                server.send(f"put {ROOT}/ctl/ping c{k}")
                if spy.wait_new(lambda s: s.startswith(f"GOT {ROOT}/ctl/ping "), 0.25):
                    break
            server.send(f"put {ROOT}/cloud/params final")
            server.send(f"put {ROOT}/ctl/ping final")
            assert spy.expect(lambda s: s == f"GOT {ROOT}/ctl/ping final", STEP_S), spy.lines
            assert not spy.got(f"{ROOT}/cloud/params"), spy.lines


def test_clients_without_the_runs_certificate_cannot_connect(certs, other_certs) -> None:
    """No certificate, another CA's certificate, plain TCP: refused; the same no-certificate
    client connects to a plain TCP router, and a TCP listener beside TLS leaks nothing."""
    ep, = _endpoints(1)
    tcp, plain = free_endpoints(2)
    ca = str((certs / "ca.pem").resolve())
    refused = {
        "no certificate": dict(connect=[ep], tls={"root_ca_certificate": ca}),
        "no certificate, mtls on": dict(connect=[ep], tls={"root_ca_certificate": ca,
                                                           "enable_mtls": True}),
        "another CA": dict(connect=[ep], certs=str(other_certs), role="agent-3"),
        "plain tcp to tls": dict(connect=["tcp/" + ep.partition("/")[2]]),
    }
    with _router(certs, ep, acl=True, extra_listen=[tcp]) as server:
        assert server.opened().startswith("OPEN")
        server.send(f"sub {ROOT}/**")
        # The four refused clients at once, each with its own connect timeout (each waits it out).
        with ExitStack() as stack:
            clients = {name: stack.enter_context(
                Node(mode="client", connect_timeout_ms=FAIL_CONNECT_MS, **spec))
                for name, spec in refused.items()}
            for name, client in clients.items():
                line = client.opened()
                assert line.startswith("FAIL") and "Unable to connect" in line, (name, line)
        # A TCP link has no certificate name, so no subject matches it under default deny.
        with (Node(mode="client", connect=[tcp]) as intruder,
              Node(mode="client", connect=[ep], certs=str(certs), role="agent-3") as agent):
            assert intruder.opened().startswith("OPEN") and agent.opened().startswith("OPEN")
            intruder.send(f"sub {ROOT}/**")
            agent.send(f"sub {ROOT}/cloud/**")
            for k in range(40):
                intruder.send(f"put {ROOT}/agent/3/state attack{k}")
                agent.send(f"put {ROOT}/agent/3/state ok{k}")
                if server.wait_new(lambda s: s.startswith(f"GOT {ROOT}/agent/3/state ok"), 0.25):
                    break
            intruder.send(f"put {ROOT}/agent/3/state final-attack")
            agent.send(f"put {ROOT}/agent/3/state final")
            assert server.expect(lambda s: s == f"GOT {ROOT}/agent/3/state final", STEP_S)
            server.send(f"put {ROOT}/cloud/params secret")
            assert agent.expect(lambda s: s == f"GOT {ROOT}/cloud/params secret", STEP_S)
            # (the intruder's link has no sentinel: nothing reaches it; checked after the
            # agent's copy of the same put has arrived)
            intruder.send(f"sub {ROOT}/cloud/**")
            assert not any("attack" in s for s in server.lines), server.lines
            assert not intruder.got(f"{ROOT}/cloud/params"), intruder.lines
    # Contrast: the very client refused above connects at once to a router without TLS.
    with Node(mode="router", listen=[plain]) as open_router:
        assert open_router.opened().startswith("OPEN")
        open_router.send(f"sub {ROOT}/**")
        with Node(mode="client", connect=[plain], connect_timeout_ms=FAIL_CONNECT_MS) as client:
            assert client.opened().startswith("OPEN")
            for k in range(40):
                client.send(f"put {ROOT}/agent/4/state attack{k}")
                if open_router.wait_new(lambda s: s.startswith(f"GOT {ROOT}/agent/4/state"), 0.25):
                    break
            assert open_router.got(f"{ROOT}/agent/4/state")


@pytest.mark.parametrize("acl", [True, False], ids=["defended", "undefended"])
def test_consensus_peer_admits_neighbour_only_on_its_own_keys(certs, acl: bool) -> None:
    """Peer 2 (neighbour 1) over mTLS in peer mode; peer 1 sends rounds as itself and as 5."""
    (ep,) = _endpoints(1)
    me = Node(mode="peer", listen=[ep], certs=str(certs), role="agent-2",
              acl=peer_access_control(RUN, 2, [1]) if acl else None)
    with me:
        assert me.opened().startswith("OPEN")
        for j in (1, 5):  # the node subscribes per neighbour; 5 is what an attacker forges
            me.send(f"sub {ROOT}/agent/{j}/round")
        me.send(f"lsub {ROOT}/alive/*")
        # The attacker holds agent-1's certificate and runs no access control of its own.
        with Node(mode="peer", connect=[ep], certs=str(certs), role="agent-1") as nbr:
            assert nbr.opened().startswith("OPEN")
            nbr.send(f"sub {ROOT}/agent/2/round")
            nbr.send(f"token {ROOT}/alive/5")
            nbr.send(f"token {ROOT}/alive/1")
            assert me.expect(lambda s: s == f"ALIVE {ROOT}/alive/1", STEP_S), me.lines
            _sentinel(nbr, [me], [f"{ROOT}/agent/5/round"], f"{ROOT}/agent/1/round")
            for k in range(40):  # and peer 2's own rounds reach its neighbour
                me.send(f"pput {ROOT}/agent/2/round mine{k}")
                if nbr.wait_new(lambda s: s.startswith(f"GOT {ROOT}/agent/2/round "), 0.25):
                    break
            assert nbr.got(f"{ROOT}/agent/2/round")
            # Defended: nothing forged by now (the sentinel's order). Undefended: the forged
            # final arrives, given a bounded wait under load (it once lagged the sentinel).
            wait = 0 if acl else STEP_S
            forged = me.expect(lambda s: s == f"GOT {ROOT}/agent/5/round final", wait) is not None
            fake_token = me.expect(lambda s: s == f"ALIVE {ROOT}/alive/5", wait) is not None
    assert forged == (not acl) and fake_token == (not acl), me.lines


def test_server_as_a_client_of_a_separate_router(certs) -> None:
    """``deepteams broker --connect``: the server's session is a remote client of the router,
    so its own rules apply: it receives agent keys and liveliness, agents receive its params."""
    (ep,) = _endpoints(1)
    with _router(certs, ep, acl=True) as router:
        assert router.opened().startswith("OPEN")
        with (Node(mode="client", connect=[ep], certs=str(certs), role="server") as server,
              Node(mode="client", connect=[ep], certs=str(certs), role="agent-3") as agent):
            assert server.opened().startswith("OPEN") and agent.opened().startswith("OPEN")
            server.send(f"sub {ROOT}/agent/*/state")
            server.send(f"lsub {ROOT}/alive/*")
            agent.send(f"sub {ROOT}/cloud/**")
            agent.send(f"token {ROOT}/alive/3")
            assert server.expect(lambda s: s == f"ALIVE {ROOT}/alive/3", STEP_S), server.lines
            for k in range(40):
                agent.send(f"pput {ROOT}/agent/3/state s{k}")
                if server.wait_new(lambda s: s.startswith(f"GOT {ROOT}/agent/3/state "), 0.25):
                    break
            assert server.got(f"{ROOT}/agent/3/state")
            for k in range(40):
                server.send(f"pput {ROOT}/cloud/params p{k}")
                if agent.wait_new(lambda s: s.startswith(f"GOT {ROOT}/cloud/params "), 0.25):
                    break
            assert agent.got(f"{ROOT}/cloud/params")
