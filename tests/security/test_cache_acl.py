"""The publishers' caches under access control: the recorder reads them, agents do not.

A restarted recorder asks every publisher's cache for what it missed (a Zenoh query on
``deepteams/<run>/**/@adv/**``, answered by the caches' queryables). Real sessions in their
own processes (zenoh_node.py), real certificates. That an agent got *nothing* is shown by a
query that completed (bounded by its timeout) after the recorder's identical query was
answered, so the cache was declared and reachable; the same steps without access control give
the agent the replies (the check can fail).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from sessions import Node

from deepteams.agents.cli import main
from deepteams.broker.recording.loop import history_selector
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.security import router_access_control, tls_endpoint

pytestmark = pytest.mark.processes

RUN = "sec2"
ROOT = f"deepteams/{RUN}"
N = 4
HISTORY = history_selector(ROOT)  # the recorder's own history query


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sec") / "certs"
    assert main(["certs", str(d), "--n", str(N)]) == 0
    return d


def _replies(node: Node, own: str) -> list[str]:
    """The replies ``node`` got from caches other than its own (on keys under ``own``)."""
    return [s for s in node.lines if s.startswith("HREPLY ") and not s.startswith(f"HREPLY {own}")]


@pytest.mark.parametrize("acl", [True, False], ids=["defended", "undefended"])
def test_only_the_recorder_reads_the_caches_and_nobody_caches_anothers_keys(certs, acl: bool) -> None:
    (ep,) = [tls_endpoint(e) for e in free_endpoints(1)]
    state1 = f"{ROOT}/agent/1/state"
    with Node(mode="router", listen=[ep], certs=str(certs), role="server",
              acl=router_access_control(RUN, N) if acl else None) as server:
        assert server.opened().startswith("OPEN")
        with (Node(mode="client", connect=[ep], certs=str(certs), role="agent-1") as owner,
              Node(mode="client", connect=[ep], certs=str(certs), role="agent-2") as other,
              Node(mode="client", connect=[ep], certs=str(certs), role="agent-3") as forger,
              Node(mode="client", connect=[ep], certs=str(certs), role="recorder") as recorder):
            for node in (owner, other, forger, recorder):
                assert node.opened().startswith("OPEN")
            for k in range(3):
                owner.send(f"cput {state1} s{k}")
            forger.send(f"cput {state1} forged")  # a cache on agent 1's key, by agent 3
            other.send(f"cput {ROOT}/agent/2/state own")
            want = {f"HREPLY {state1} s{k}" for k in range(3)} | {f"HREPLY {ROOT}/agent/2/state own"}
            if not acl:  # undefended, the forger's cache answers too (its queryable may come later)
                want.add(f"HREPLY {state1} forged")
            for _ in range(20):  # bounded: the router may learn of the queryables a bit later
                recorder.send(f"hget {HISTORY}")
                if want <= set(recorder.lines):
                    break
            else:
                pytest.fail(f"the recorder's history query was never fully answered: {recorder.lines}")
            other.send(f"hget {HISTORY}")  # what the recorder may ask, by an agent
            other.send(f"hget {state1}/@adv/**?_anyke")  # agent 1's cache, directly
            owner.send(f"hget {ROOT}/agent/2/state/@adv/**?_anyke")
            # (A session's own caches answer its own queries locally: those are not stolen.)
            stolen = _replies(other, f"{ROOT}/agent/2/") + _replies(owner, f"{ROOT}/agent/1/")
            forged = [s for s in recorder.lines if s == f"HREPLY {state1} forged"]
    if acl:
        assert stolen == [] and forged == [], (stolen, forged)
    else:  # the same queries, undefended: agents read each other's caches, and a forgery counts
        assert stolen and forged, (stolen, forged)
