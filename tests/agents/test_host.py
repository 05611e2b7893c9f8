"""``deepteams agent SCENARIO --ids SPEC``: one command per host of a multi-machine run. It
starts those agents, restarts a crashed one exactly (as ``deepteams run`` does), writes
pids.json and the journals in --out, exits 0 when all finished and 1 naming one that failed for
good. Real processes on loopback: a ``deepteams broker`` and a host command. Before, each agent
of another host was started by hand and a crash ended the run."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import Launched, wait_for

from deepteams.agents.cli import main
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

N, T = 6, 150
SC = ["example1-constrained", "--n", str(N), "--steps", str(T)]


def _team(tmp_path: Path, *host_args: str) -> tuple[Launched, Launched, Path, Path]:
    ep = free_endpoint()
    broker_out, host_out = tmp_path / "broker", tmp_path / "host"
    broker = Launched("broker", *SC, "--run", "hosts", "--listen", ep, "--out", str(broker_out),
                      "--period", "0.04")
    host = Launched("agent", *SC, "--ids", "0-5", "--run", "hosts", "--connect", ep, "--out", str(host_out),
                    *host_args)
    return broker, host, broker_out, host_out


def _kill_agent_once_running(host_out: Path, i: int) -> int:
    pids = host_out / "pids.json"
    wait_for(lambda: pids.exists() and (host_out / "state" / f"agent-{i}.jnl").exists()
             and (host_out / "state" / f"agent-{i}.jnl").stat().st_size > 4000, 60, f"agent {i} stepping")
    pid = json.loads(pids.read_text())["agents"][str(i)]
    os.kill(pid, signal.SIGKILL)
    return pid


def test_a_crashed_agent_on_a_host_is_restarted_and_the_run_is_exact(tmp_path: Path) -> None:
    broker, host, broker_out, host_out = _team(tmp_path)
    try:
        killed = _kill_agent_once_running(host_out, 2)
        code, out, err = host.wait(180)
        assert code == 0, err[-2000:]
        assert "6 agents on this host finished (1 restart)" in out
        bcode, _, berr = broker.wait(60)
        assert bcode == 0, berr[-2000:]
    finally:
        host.close()
        broker.close()
    pids = json.loads((host_out / "pids.json").read_text())
    assert set(pids["agents"]) == {str(i) for i in range(N)} and pids["agents"]["2"] != killed
    assert sorted(p.name for p in (host_out / "state").iterdir()) == sorted(
        [f"agent-{i}.jnl" for i in range(N)] + ["supervisor.jnl"])
    ref = simulate(load("example1-constrained", overrides={"team.n": N, "team.T": T}))
    with np.load(broker_out / "trajectory.npz") as z:
        np.testing.assert_allclose(z["x"], ref.x, rtol=0, atol=1e-9)


def test_an_agent_lost_for_good_fails_the_host_naming_it(tmp_path: Path) -> None:
    broker, host, _, _ = _team(tmp_path, "--restarts", "0")
    try:
        _kill_agent_once_running(tmp_path / "host", 4)
        code, _, err = host.wait(120)
    finally:
        host.close()
        broker.close()
    assert code == 1 and "agent 4 exited with code -9" in err, err[-2000:]


@pytest.mark.parametrize("spec", ["7", "3-1", "a", "0,,2", "-1"])
def test_a_bad_spec_exits_2_naming_ids(spec: str, capsys) -> None:
    code = main(["agent", *SC, "--ids", spec, "--run", "r"])
    assert code == 2 and "--ids" in capsys.readouterr().err


def test_a_zenoh_config_file_changes_where_a_recorder_connects(tmp_path: Path) -> None:
    """Observable: the recorder's --connect names a port where nothing listens; the user's Zenoh
    file names the broker's router, and the recorder records the run. Without the file the same
    command cannot open Zenoh (exit 1). The recorder finishes on the run's stop (--until-stop),
    as across hosts: the host's agents and the broker stay while its token is there."""
    from deepteams.broker.analysis import analyze

    ep, nothing = free_endpoint(), free_endpoint()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(f'{{ connect: {{ endpoints: ["{ep}"] }} }}  // the broker, not --connect')
    rec_args = ["record", "--run", "hosts", "--connect", nothing, "--scenario", "example1-constrained",
                "--n", str(N), "--steps", "40"]
    alone = Launched(*rec_args, "--out", str(tmp_path / "none.mcap"), "--wait", "1")
    try:
        code, _, err = alone.wait(60)
    finally:
        alone.close()
    assert code == 1 and "cannot open Zenoh" in err, err[-1000:]
    broker = Launched("broker", "example1-constrained", "--n", str(N), "--steps", "40", "--run", "hosts",
                      "--listen", ep, "--out", str(tmp_path / "broker"), "--period", "0.03")
    recorder = Launched(*rec_args, "--out", str(tmp_path / "run.mcap"), "--zenoh-config", str(cfg),
                        "--wait", "30", "--until-stop")
    try:
        wait_for(lambda: (tmp_path / "run.mcap").exists(), 60, "the recorder's file")
        host = Launched("agent", "example1-constrained", "--n", str(N), "--steps", "40", "--ids", "0-5",
                        "--run", "hosts", "--connect", ep, "--out", str(tmp_path / "host"))
        try:
            code, _, err = recorder.wait(120)
            assert code == 0, err[-1000:]
            assert host.wait(60)[0] == 0
        finally:
            host.close()
        assert broker.wait(60)[0] == 0
    finally:
        recorder.close()
        broker.close()
    res = analyze(tmp_path / "run.mcap")
    assert res["messages"] > 6 * 40 and res["states_missing"] == 0, (res["messages"], res["states_missing"])


def test_two_hosts_of_secure_batched_groups_equal_solve(tmp_path: Path) -> None:
    """Two host commands of batched groups (one identity group-<a>-<b> each) and a secure broker
    that knows the groups (--groups): the broker's --out equals solve; a crashed group on a host
    is restarted exactly."""
    from deepteams.common.security import tls_endpoint

    certs = tmp_path / "certs"
    assert main(["certs", str(certs), "--n", "12", "--groups", "0-3,4-7,8-11"]) == 0
    sc_args = ["example1-constrained", "--n", "12", "--steps", "60"]
    ep = tls_endpoint(free_endpoint())
    broker = Launched("broker", *sc_args, "--run", "gh", "--listen", ep, "--out", str(tmp_path / "b"),
                      "--certs", str(certs), "--groups", "0-3,4-7,8-11", "--period", "0.03")
    hosts = [Launched("agent", *sc_args, "--ids", ids, "--agents-per-process", "4", "--run", "gh",
                      "--connect", ep, "--certs", str(certs), "--out", str(tmp_path / name))
             for ids, name in (("0-7", "A"), ("8-11", "B"))]
    try:
        jnl = tmp_path / "A" / "state" / "agents-4-7.jnl"
        wait_for(lambda: jnl.exists() and jnl.stat().st_size > 6000, 60, "group 4-7 stepping")
        os.kill(json.loads((tmp_path / "A" / "pids.json").read_text())["agents"]["5"], signal.SIGKILL)
        outs = []
        for h in hosts:
            code, out, err = h.wait(180)
            assert code == 0, err[-2000:]
            outs.append(out)
        assert "8 agents on this host finished (1 restart)" in outs[0], outs
        bcode, _, berr = broker.wait(60)
        assert bcode == 0, berr[-2000:]
    finally:
        for h in hosts:
            h.close()
        broker.close()
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["dropped"] == 0 and summary["agents_reporting"] == 12, summary
    ref = simulate(load("example1-constrained", overrides={"team.n": 12, "team.T": 60}))
    with np.load(tmp_path / "b" / "trajectory.npz") as z:
        np.testing.assert_allclose(z["x"], ref.x, rtol=0, atol=1e-9)
