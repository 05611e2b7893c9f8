"""Whole runs under attack: ``deepteams run --secure`` shrugs it off, the plain run does not.

Three attacker sessions try to join a run while it is stepping: one over TLS without a
certificate, one over plain TCP, one holding agent 3's certificate. Whoever gets in forges, on
each of several cloud broadcasts it sees, agent 4's state for the next step, a deep state, the
public parameters, agent 4's registration and two registrations of agent 3 (for phase 99, and a
different one for phase 0), and finally a stop. The run is ``attack-timevarying`` (its factors
change at step 29, so registration phases matter) paced at ``PERIOD`` seconds per step, so
forgeries for step k + 1 land before the server's own broadcast of it.

- Secure: only agent 3's certificate connects; its forgeries are dropped by the router's access
  control (other agents' keys, the server's keys) or by the server's own checks (its own
  registration key: once per phase, only phases the run has reached). The trajectory equals
  ``deepteams solve`` bit for bit, the status is finished, the recording holds no forgery.
- Plain: the TCP session connects and the identical forgeries change the trajectory, so the
  secure assertions can fail.

Synchronisation: attackers start once the run's router accepts connections, act only on
broadcasts they received (each wait bounded), and the run is seen stepping after every
attacker's connection attempt ended. No fixed sleep.
"""

from __future__ import annotations

import json
import os
import socket
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from sessions import FAIL_CONNECT_MS, Node
from tests_agents_procs import Forked, wait_for

from deepteams.agents.cli import main
from deepteams.agents.summary import server_report
from deepteams.common.errors import ProtocolError
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint
from deepteams.common.runtime.views import recording_report
from deepteams.common.security import tls_endpoint
from deepteams.common.simulate import simulate
from deepteams.common.structures import structure_of
from deepteams.common.wire import (
    CLOUD,
    Control,
    Deep,
    Keys,
    Params,
    Register,
    State,
    decode,
    encode,
)

pytestmark = pytest.mark.processes

SCENARIO = "attack-timevarying"
N, T = 6, 80
PERIOD = 0.1  # seconds per step: the run lasts >= T * PERIOD, attackers' forgeries land in time
ROUNDS = 5  # broadcasts the attacker forges after
FAKE_LIVE = 99  # marks the attacker's own Deep (a session also receives what it puts)
SEEN_S = 30.0  # a broadcast arrives within this
RUN_S = 240.0


def _accepting(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


def _forgeries(sc, run: str, k: int) -> list[tuple[str, bytes]]:
    """Everything an attacker would like the run to believe about step k + 1."""
    keys, st = Keys(run), structure_of(sc)
    m, d, du = st.m, sc.d_x, sc.d_u
    public = np.asarray(st.public_of_members(st.members(0)), dtype=float)
    now, seq = time.time_ns(), 10_000 + k
    msgs = [
        (keys.state(4), State(4, k + 1, seq, now, x=(5.0,) * d, contrib=(5.0,) * (m * d),
                              u_prev=(0.0,) * du)),
        (keys.deep, Deep(CLOUD, k + 1, seq, now, xbar=(3.0,) * d, X=(3.0,) * (m * d),
                         s=(0.0,) * d, live=FAKE_LIVE)),
        (keys.params, Params(CLOUD, k + 1, seq, now, n=sc.n, epoch=0, public=tuple(2.0 * public))),
        (keys.register(4), Register(4, -1, seq, now, alpha=5.0, c=(5.0,) * m, gamma=1.0,
                                    r=(0.0,) * d, pid=1, epoch=0)),
        (keys.register(3), Register(3, -1, seq, now, alpha=1.0, c=(1.0,) * m, gamma=1.0,
                                    r=(0.0,) * d, pid=1, epoch=99)),
        (keys.register(3), Register(3, -1, seq + 1, now, alpha=5.0, c=(5.0,) * m, gamma=1.0,
                                    r=(0.0,) * d, pid=1, epoch=0)),
    ]
    return [(key, encode(msg)) for key, msg in msgs]


def _genuine_deep(node: Node, key: str, after: int) -> int:
    """The step of the next cloud broadcast (not our own forgery) later than ``after``."""
    prefix = f"GOTB {key} "

    def is_new(line: str) -> bool:
        if not line.startswith(prefix):
            return False
        try:
            d = decode(bytes.fromhex(line[len(prefix):]), expect=Deep, sender=CLOUD)
        except ProtocolError:
            return False
        return d.live != FAKE_LIVE and d.step > after

    line = node.wait_new(is_new, SEEN_S)
    assert line is not None, f"no cloud broadcast after step {after} within {SEEN_S:g} s"
    return decode(bytes.fromhex(line[len(prefix):])).step


def _attacked_run(tmp: Path, certs: Path, secure: bool) -> dict:
    run = f"atk{'s' if secure else 'p'}{os.getpid()}"
    keys = Keys(run)
    tcp = free_endpoint()
    tls = tls_endpoint(tcp)
    out = tmp / ("secure" if secure else "plain")
    args = ["run", SCENARIO, "--n", str(N), "--steps", str(T), "--period", str(PERIOD),
            "--run", run, "--listen", tls if secure else tcp, "--out", str(out), "--no-progress",
            "--json", *(["--certs", str(certs)] if secure else [])]
    attackers = {
        "no certificate": dict(connect=[tls], tls={"root_ca_certificate": str(certs / "ca.pem")}),
        "plain tcp": dict(connect=[tcp]),
        "agent-3's certificate": dict(connect=[tls], certs=str(certs), role="agent-3"),
    }
    sc = load(SCENARIO, overrides={"team.n": N, "team.T": T})
    launched = Forked(*args)  # a fork of the tests' launcher, as deepteams study runs its runs
    try:
        wait_for(lambda: _accepting(tcp), 60, f"the run's router on {tcp}")
        with ExitStack() as stack:
            nodes = {name: stack.enter_context(
                Node(mode="client", connect_timeout_ms=FAIL_CONNECT_MS, **spec))
                for name, spec in attackers.items()}
            opened = {name: node.opened() for name, node in nodes.items()}
            inside = [name for name, line in opened.items() if line.startswith("OPEN")]
            assert len(inside) == 1, opened
            attacker = nodes[inside[0]]
            attacker.send(f"bsub {keys.deep}")
            k = _genuine_deep(attacker, keys.deep, -1)  # it has reached the running run
            first = k
            for _ in range(ROUNDS):
                for key, payload in _forgeries(sc, run, k):
                    attacker.send(f"bput {key} {payload.hex()}")
                k = _genuine_deep(attacker, keys.deep, k)
            stop = Control(CLOUD, -1, 10_000, time.time_ns(), reason="finished")
            attacker.send(f"bput {keys.ctl('stop')} {encode(stop).hex()}")
            after_stop = _genuine_deep(attacker, keys.deep, k)
        code, stdout, err = launched.wait(RUN_S)
        assert launched.leftovers() == []
    finally:
        launched.close()
    assert code == 0 or not secure, err[-2000:]
    summary = json.loads(stdout)
    with np.load(out / "trajectory.npz") as z:
        traj = {name: z[name] for name in ("x", "u", "xbar")}
    return {"summary": summary, "traj": traj, "opened": opened, "inside": inside[0],
            "first": first, "last": k, "after_stop": after_stop, "out": out, "keys": keys}


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("atk") / "certs"
    assert main(["certs", str(d), "--n", str(N)]) == 0
    return d


@pytest.fixture(scope="module")
def reference():
    sc = load(SCENARIO, overrides={"team.n": N, "team.T": T})
    return simulate(sc, "decomposed")


def test_attacks_on_a_secure_run_have_no_effect(tmp_path, certs, reference) -> None:
    got = _attacked_run(tmp_path, certs, secure=True)
    opened, summary, keys = got["opened"], got["summary"], got["keys"]
    assert got["inside"] == "agent-3's certificate", opened
    for name in ("no certificate", "plain tcp"):
        assert opened[name].startswith("FAIL") and "Unable to connect" in opened[name], opened
    # The attacks happened while the run stepped, and it went on after the fake stop.
    assert 0 <= got["first"] < got["last"] < got["after_stop"] <= T - 1
    assert summary["status"] == "finished" and summary["secure"] is True, summary
    for name in ("x", "u", "xbar"):
        assert np.array_equal(got["traj"][name], getattr(reference, name)), name
    assert summary["cost"] == reference.cost
    # Its own registration key reached the server, whose checks dropped the lies: phase 99
    # every round (the different phase-0 one too, or ignored as stale once phase 1 began).
    reasons = server_report(got["out"])["drop_reasons"]
    assert reasons.get("registration for phase 99", 0) >= ROUNDS, reasons
    # Nothing forged reached the recorder (it subscribes to everything the router forwards).
    rep = recording_report(got["out"])
    written = {key: c["written"] for key, c in rep["channels"].items()}
    assert rep["complete"] and rep["totals"]["missing"] == 0
    assert written[keys.ctl("stop")] == 1
    assert written[keys.deep] == T
    assert written[keys.state(4)] == T
    assert written[keys.params] == len(load(SCENARIO, overrides={"team.n": N,
                                                                 "team.T": T}).phase_starts)


def test_the_same_attacks_change_a_plain_run(tmp_path, certs, reference) -> None:
    got = _attacked_run(tmp_path, certs, secure=False)
    assert got["inside"] == "plain tcp", got["opened"]
    x = got["traj"]["x"]
    assert not np.array_equal(x, reference.x, equal_nan=True)
    assert got["summary"]["cost"] != reference.cost
    # Not only the fake stop (which leaves the rest of the trajectory unknown): the forged deep
    # states and agent 4's forged states moved the agents while they still ran.
    ran = np.isfinite(x).all(axis=(1, 2))
    assert ran[: got["first"] + 1].all() and np.any(x[ran] != reference.x[ran])


def test_secure_consensus_run_is_the_plain_one(tmp_path) -> None:
    """Peers over mTLS, each with its own access control, and the recorder as a peer with its
    own: the same trajectory as the plain consensus run, and a complete recording."""
    common = ["run", "example1", "--n", "6", "--steps", "10", "--mode", "consensus",
              "--rounds", "5", "--no-progress", "--json"]
    got = {}
    for name, extra in (("plain", []), ("secure", ["--secure"])):
        launched = Forked(*common, "--out", str(tmp_path / name), *extra)
        try:
            code, stdout, err = launched.wait(RUN_S)
            assert code == 0, err[-2000:]
            assert launched.leftovers() == []
        finally:
            launched.close()
        got[name] = json.loads(stdout)
        assert got[name]["status"] == "finished" and got[name]["recording"]["complete"], got[name]
    assert got["secure"]["secure"] is True and (tmp_path / "secure" / "certs" / "ca.pem").is_file()
    with (np.load(tmp_path / "plain" / "trajectory.npz") as p,
          np.load(tmp_path / "secure" / "trajectory.npz") as s):
        for name in ("x", "u", "xbar"):
            assert np.array_equal(p[name], s[name]), name
    assert got["secure"]["cost"] == got["plain"]["cost"]


@pytest.mark.parametrize("args, option", [
    (["--listen", "tls/127.0.0.1:7"], "--listen"),  # a TLS endpoint without certificates
    (["--secure", "--listen", "tcp/127.0.0.1:7"], "--listen"),  # a secure run on plain TCP
    (["--certs", "no-such-dir"], "--certs"),
])
def test_run_refuses_inconsistent_security_options(tmp_path, capsys, args, option) -> None:
    code = main(["run", "example1", "--n", "2", "--steps", "2", "--no-progress",
                 "--out", str(tmp_path / "run"), *args])
    assert code == 2
    assert f"deepteams run: {option}:" in capsys.readouterr().err


def test_a_certs_dir_missing_a_role_is_refused(tmp_path, capsys) -> None:
    certs = tmp_path / "certs"
    assert main(["certs", str(certs), "--n", "2"]) == 0
    (certs / "agent-1.key").unlink()
    code = main(["run", "example1", "--n", "2", "--steps", "2", "--no-progress",
                 "--out", str(tmp_path / "run"), "--certs", str(certs)])
    assert code == 2 and "agent-1.key is missing" in capsys.readouterr().err
    for cmd in (["broker", "example1", "--n", "2", "--run", "r", "--certs", str(tmp_path / "none")],
                ["agent", "example1", "--n", "2", "--id", "1", "--run", "r", "--certs", str(certs)],
                ["agent", "example1", "--n", "2", "--id", "0", "--run", "r",
                 "--connect", "tls/127.0.0.1:7"]):
        assert main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert "--certs" in err or "--connect" in err, err
