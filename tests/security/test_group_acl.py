"""A batched group is one identity (agents/batch.py): ``group-<a>-<b>`` speaks for its own agents
only, and the cloud server sums a group's partial aggregate only if it is the sum of its rows.

Both defences are shown first to fail without them: the router without its access control
delivers group 0-3's forgeries on group 4-7's keys (and an agent's); the server without its
check of the partial broadcasts the aggregate a lying group made up.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from sessions import STEP_S, Node

from deepteams.agents.cli import main
from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.security import router_access_control, tls_endpoint

pytestmark = pytest.mark.processes

RUN = "grp1"
ROOT = f"deepteams/{RUN}"
N = 8
GROUPS = [(0, 3), (4, 7)]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("grp") / "certs"
    assert main(["certs", str(d), "--n", str(N), "--agents-per-process", "4"]) == 0
    assert (d / "group-0-3.pem").exists() and (d / "group-4-7.key").exists()
    return d


def test_certs_for_groups_by_spec_and_bad_specs(tmp_path: Path, capsys) -> None:
    assert main(["certs", str(tmp_path / "c"), "--n", "10", "--groups", "0-4,5-9"]) == 0
    assert {p.name for p in (tmp_path / "c").glob("group-*.pem")} == {"group-0-4.pem", "group-5-9.pem"}
    for spec, what in (("0-4,3-9", "overlap"), ("0-10", "ids 0..9"), ("4-2", "a <= b"), ("x", "range a-b")):
        assert main(["certs", str(tmp_path / spec), "--n", "10", "--groups", spec]) == 2
        err = capsys.readouterr().err
        assert "--groups" in err and what in err, err
        assert not (tmp_path / spec).exists()


@contextlib.contextmanager
def _router(certs: Path, acl: bool, subscribed: tuple[str, ...]):
    """The server's router (its access control, or none) subscribed to ``subscribed`` and to
    the tokens; (its Node, its endpoint)."""
    (ep,) = [tls_endpoint(e) for e in free_endpoints(1)]
    with Node(mode="router", listen=[ep], certs=str(certs), role="server",
              acl=router_access_control(RUN, N, groups=GROUPS) if acl else None) as server:
        assert server.opened().startswith("OPEN")
        for key in subscribed:
            server.send(f"sub {ROOT}/{key}")
        server.send(f"lsub {ROOT}/alive/*")
        yield server, ep


def _put_until_through(server: Node, attacker: Node, forged: list[str], sender: Node, allowed: str) -> None:
    """The attacker's forgeries, then the sender's put on ``allowed``, again until that arrives
    (bounded)."""
    for k in range(40):
        for key in forged:
            attacker.send(f"put {key} attack{k}")
        sender.send(f"put {allowed} ok{k}")
        if server.wait_new(lambda s: s.startswith(f"GOT {allowed} "), 0.25) or server.got(allowed):
            return
    pytest.fail("the group's own batch never arrived")


@pytest.mark.parametrize("acl", [True, False], ids=["defended", "undefended"])
def test_group_0_3_cannot_speak_for_group_4_7_or_an_agent(certs, acl: bool) -> None:
    attack = [f"{ROOT}/group/4-7/batch", f"{ROOT}/group/4-7/register", f"{ROOT}/agent/5/state",
              f"{ROOT}/group/0-7/batch"]
    allowed = f"{ROOT}/group/0-3/batch"
    with _router(certs, acl, ("group/*/batch", "group/*/register", "agent/*/state")) as (server, ep):  # noqa: SIM117
        with Node(mode="client", connect=[ep], certs=str(certs), role="group-0-3") as attacker:
            assert attacker.opened().startswith("OPEN")
            attacker.send(f"sub {ROOT}/cloud/**")
            attacker.send(f"token {ROOT}/alive/4-7")  # a forged token first ...
            attacker.send(f"token {ROOT}/alive/0-3")  # ... then its own, on the same link
            assert server.expect(lambda s: s == f"ALIVE {ROOT}/alive/0-3", STEP_S), server.lines
            _put_until_through(server, attacker, attack, attacker, allowed)  # the sentinel: its own key
            for key in attack:
                attacker.send(f"put {key} final")
            attacker.send(f"put {allowed} final")
            assert server.expect(lambda s: s == f"GOT {allowed} final", STEP_S), server.lines
            if acl:  # nothing forged came before the group's own last put
                forged = {key: server.got(key, "final") for key in attack}
                token = server.expect(lambda s: s == f"ALIVE {ROOT}/alive/4-7", 0) is not None
            else:  # each forgery comes, if not already seen (a loaded machine's callbacks lag)
                forged = {key: server.expect(lambda s, key=key: s == f"GOT {key} final", STEP_S) is not None
                          for key in attack}
                token = server.expect(lambda s: s == f"ALIVE {ROOT}/alive/4-7", STEP_S) is not None
    if acl:
        assert not any(forged.values()) and not token, (forged, token)
    else:  # the same puts without the access control all arrive: the check above can fail
        assert all(forged.values()) and token, (forged, token)


@pytest.mark.parametrize("acl", [True, False], ids=["defended", "undefended"])
def test_a_grouped_agents_own_identity_cannot_register_it_alone(certs, acl: bool) -> None:
    """`deepteams certs --agents-per-process 4` also writes agent-<i> certificates, and the
    router let agent-1 put on agent/1/**: one Register there, before its group's, made the
    server refuse group 0-3 as overlapping (the run's registration timed out). An agent of a
    group now speaks only through the group's identity. The window: after group 0-3's own put,
    sent later on another link, has arrived, and STEP_S more."""
    forged = [f"{ROOT}/agent/1/register", f"{ROOT}/agent/1/state"]
    allowed = f"{ROOT}/group/0-3/batch"
    with _router(certs, acl, ("agent/*/register", "agent/*/state", "group/*/batch")) as (server, ep):  # noqa: SIM117
        with Node(mode="client", connect=[ep], certs=str(certs), role="agent-1") as attacker, \
                Node(mode="client", connect=[ep], certs=str(certs), role="group-0-3") as group:
            assert attacker.opened().startswith("OPEN") and group.opened().startswith("OPEN")
            attacker.send(f"token {ROOT}/alive/1")
            _put_until_through(server, attacker, forged, group, allowed)
            # One window of STEP_S for any forgery (the undefended ones come within it, each).
            server.expect(lambda s: any(s.startswith(f"GOT {key} ") for key in forged), STEP_S)
            came = {key: server.expect(lambda s, key=key: s.startswith(f"GOT {key} "), 0 if acl else STEP_S)
                    is not None for key in forged}
            token = server.expect(lambda s: s == f"ALIVE {ROOT}/alive/1", 0 if acl else STEP_S) is not None
    if acl:
        assert not any(came.values()) and not token, (came, token)
    else:  # the same puts without the access control arrive
        assert all(came.values()) and token, (came, token)


HOSTILE = Path(__file__).with_name("hostile_group.py")


@pytest.mark.parametrize("how", ["tenfold", "overflow", "cancel"])
@pytest.mark.parametrize("check", [True, False], ids=["defended", "undefended"])
def test_a_wrong_partial_is_refused_not_summed(tmp_path: Path, check: bool, how: str) -> None:
    """A real server and a group (a real Zenoh client) that reports a partial ten times the sum
    of its true rows, with those rows, with rows whose sum overflows (each finite, as decode
    demands) or with rows whose contributions cancel (+-1e300: the check's tolerance, scaled
    by the rows' size, let any partial pass): the aggregate broadcast is the lie's without the
    check; with it the lie never reaches a deep state (the server sums the rows' own partial),
    and a partial outside the tolerance is dropped, named."""
    p = subprocess.run([sys.executable, str(HOSTILE), str(tmp_path), json.dumps(check), how],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["deeps"], got  # the server broadcast something either way
    lied = [d for d in got["deeps"] if abs(d["X"] - got["lie"]) < 1e-9]
    if check:
        assert not lied, got
        if how != "cancel":  # near the rows' sum to the rows' (huge) rounding: not summed all the same
            assert any("partial aggregate" in r for r in got["drop_reasons"]), got
    else:
        assert lied and lied[0]["step"] == 0, got
