"""Consensus and predicted modes over real processes: the protocol computes W^K z_0 exactly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from oracles import (
    chebyshev_rounds,
    grid_adjacency,
    joint_lq_open_loop,
    metropolis,
    ring_adjacency,
    slem,
)
from tests_agents_procs import Launched, run_json, wait_for

from deepteams.agents.summary import server_report
from deepteams.common.control.gauge import deep
from deepteams.common.model.scenario import load
from deepteams.common.runtime.views import recording_report
from deepteams.common.simulate import simulate, simulate_informed
from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

pytestmark = pytest.mark.processes


@pytest.mark.parametrize(("topology", "accel", "K"), [("ring", None, 5), ("grid", "chebyshev", 8)])
def test_consensus_rounds_over_zenoh_equal_the_matrix_iteration(tmp_path: Path, topology, accel,
                                                                 K) -> None:
    name, n, T = "example1-constrained", 8, 15
    args = ["run", name, "--n", str(n), "--steps", str(T), "--mode", "consensus", "--topology",
            topology, "--rounds", str(K), "--out", str(tmp_path)]
    if accel:
        args += ["--accel", accel]
    summary = run_json(*args)
    assert summary["status"] == "finished" and summary["mode"] == "consensus"
    assert not server_report(tmp_path)  # no cloud server in the loop
    sc = load(name, overrides={"team.n": n, "team.T": T})
    cfg = ConsensusConfig(topology=topology, rounds=K, accel=accel)
    topo = build_topology(cfg, n, sc.x0, seed=sc.seed)
    with np.load(tmp_path / "trajectory.npz") as f:
        x = f["x"]
    xhat = np.load(tmp_path / "trajectory.npz")["xhat"]
    # The references are built here, not by the consensus module: the graph (a ring, or the
    # 2 x 4 lattice), its Metropolis weights, and the rounds as an explicit matrix power or as
    # the Chebyshev polynomial of W on its eigen-decomposition.
    W = metropolis(ring_adjacency(n) if topology == "ring" else grid_adjacency(2, 4))
    np.testing.assert_allclose(topo.W, W, rtol=0, atol=1e-15)
    WK = np.linalg.matrix_power(W, K)
    for k in range(T):
        z0 = sc.alpha[:, None] * x[k]
        ref = chebyshev_rounds(W, z0, K, slem(W)) if accel else WK @ z0
        np.testing.assert_allclose(xhat[k], ref, rtol=0, atol=1e-12)
    sim = simulate_informed(sc, ConsensusEstimator(topo, accel))
    np.testing.assert_allclose(x, sim.x, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(sim.cost, rel=1e-9)
    # Per agent and step K round messages and its state; one registration and one report each.
    rep = recording_report(tmp_path)
    assert rep["complete"] and rep["totals"]["missing"] == 0
    written = {key: c["written"] for key, c in rep["channels"].items()}
    run = summary["run"]
    for i in range(n):
        assert written[f"deepteams/{run}/agent/{i}/round"] == T * K + topo.registration_rounds, i
        assert written[f"deepteams/{run}/agent/{i}/state"] == T, i
        assert written[f"deepteams/{run}/agent/{i}/report"] == 1, i
    assert summary["messages"] == sum(written.values())


def test_consensus_run_has_no_broker_process(tmp_path: Path) -> None:
    run = Launched("run", "example1", "--n", "5", "--steps", "30", "--mode", "consensus",
                   "--rounds", "3", "--round-timeout", "10", "--no-record", "--out", str(tmp_path),
                   "--json")
    try:
        seen = []
        wait_for(lambda: seen.append(len(run.children())) or seen[-1] >= 5, 20, "5 agents")
        code, out, err = run.wait(timeout=60)
        assert code == 0, err[-1000:]
        assert max(seen) == 5  # the n agents, and nothing else
        assert json.loads(out)["status"] == "finished"
        assert run.leftovers() == []
    finally:
        run.close()


def test_enough_chebyshev_rounds_reproduce_the_broadcast_run(tmp_path: Path) -> None:
    summary = run_json("run", "example1-constrained", "--n", "6", "--steps", "20", "--mode",
                       "consensus", "--topology", "ring", "--accel", "chebyshev", "--tol", "1e-13",
                       "--out", str(tmp_path))
    ref = simulate(load("example1-constrained", overrides={"team.n": 6, "team.T": 20}))
    assert summary["deep_error"] < 1e-10
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)


def test_predicted_mode_reproduces_broadcast_when_unconstrained_and_noiseless(tmp_path) -> None:
    summary = run_json("run", "example1", "--n", "8", "--steps", "30", "--mode", "predicted",
                       "--out", str(tmp_path))
    sc = load("example1", overrides={"team.n": 8, "team.T": 30})
    ref = simulate(sc)
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    # Independently of the project's solvers: the optimum of the joint problem (oracles.py).
    assert summary["cost"] == pytest.approx(joint_lq_open_loop(sc)[2], rel=1e-9)
    assert summary["deep_error"] < 1e-9
    pred = simulate_informed(sc, "predicted")
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], pred.x, rtol=0, atol=1e-9)
        xbar = np.stack([deep(xk, sc.alpha) for xk in f["x"]])
        np.testing.assert_allclose(f["xbar"], xbar, atol=1e-12)
    # No communication after registration: per agent T states (for the log) and one report;
    # the cloud answers the registrations once (parameters and the registered deep state) and
    # reports once. Registrations are retried with back-off when unanswered: at least one each.
    rep = recording_report(tmp_path)
    assert rep["complete"] and rep["totals"]["missing"] == 0
    written = {key: c["written"] for key, c in rep["channels"].items()}
    root = f"deepteams/{summary['run']}"
    for i in range(8):
        assert written[f"{root}/agent/{i}/state"] == 30, i
        assert written[f"{root}/agent/{i}/report"] == 1, i
        assert written[f"{root}/agent/{i}/register"] >= 1, i
    assert written[f"{root}/cloud/deep"] == written[f"{root}/cloud/params"] == 1
    assert written[f"{root}/cloud/report"] == 1
    assert not any(key.endswith("/round") for key in written)
    assert summary["messages"] == sum(written.values())
