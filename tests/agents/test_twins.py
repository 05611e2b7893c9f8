"""Every built-in scenario x every mode reproduces its in-process twin, over real processes.

broadcast: ``deepteams solve`` (the structure's own simulator); predicted: every agent
propagating its own prediction (simulate_informed "predicted"); consensus: K rounds of the same
iteration in matrix form (simulate_informed with ConsensusEstimator). One battery for the base
model, sub-populations, features and soft structural constraints: the runtime never asks which
kind it runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import run_json  # noqa: F401  (see conftest)

from deepteams.common.model.scenario import builtin_names, load
from deepteams.common.simulate import simulate, simulate_informed
from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

pytestmark = pytest.mark.processes

N, T = 8, 12
ROUNDS = 8
# Attacks that start or end mid-run change the factors: predicted mode refuses them (below).
PREDICTABLE = [s for s in builtin_names() if len(load(s).phase_starts) == 1]


def _steps(name: str) -> int:
    """T = 12, or long enough for every attack to start and end."""
    sc = load(name, overrides={"team.n": N})
    return min(sc.T, max([T] + [min(a.end, sc.T - 2) + 2 for a in sc.attacks]))


def _scenario(name: str):
    return load(name, overrides={"team.n": N, "team.T": _steps(name)})


def _check(tmp_path: Path, summary: dict, twin, tol: float) -> None:
    assert summary["status"] == "finished", summary.get("error")
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], twin.x, rtol=0, atol=tol)
        np.testing.assert_allclose(f["u"], twin.u, rtol=0, atol=tol)
    assert summary["cost"] == pytest.approx(twin.cost, rel=tol, abs=tol)
    assert summary["max_violation"] == pytest.approx(twin.max_violation, abs=1e-12)


@pytest.mark.parametrize("name", builtin_names())
def test_broadcast_reproduces_solve(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--n", str(N), "--steps", str(_steps(name)), "--out", str(tmp_path),
                       "--no-record")
    sc = _scenario(name)
    # The base model's simulator is the agents' arithmetic to the last bit; the Section 4
    # simulators compute the same law vectorized in another order (rounding only).
    _check(tmp_path, summary, simulate(sc), 0.0 if sc.kind == "base" else 1e-12)


@pytest.mark.parametrize("name", ["example1-constrained-attacked", "attack-timevarying"])
def test_agents_solving_the_global_problem_is_the_same_run(name: str, tmp_path: Path) -> None:
    """The paper's form (every agent solves the global problem, ``--global-solver agents``)
    and the default (the server solves it once per step and sends its solution) are one run:
    both are ``solve`` to the last bit, across the attack's phases too."""
    sc = _scenario(name)
    twin = simulate(sc)
    for solver in ("agents", "server"):
        out = tmp_path / solver
        summary = run_json("run", name, "--n", str(N), "--steps", str(sc.T), "--out", str(out),
                           "--no-record", "--global-solver", solver)
        assert summary["global_solver"] == solver
        _check(out, summary, twin, 0.0)


@pytest.mark.parametrize("name", PREDICTABLE)
def test_predicted_reproduces_its_twin(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--mode", "predicted", "--n", str(N), "--steps", str(_steps(name)),
                       "--out", str(tmp_path), "--no-record")
    _check(tmp_path, summary, simulate_informed(_scenario(name), "predicted"), 1e-12)


@pytest.mark.parametrize("name", builtin_names())
def test_consensus_reproduces_its_twin(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--mode", "consensus", "--topology", "ring", "--rounds",
                       str(ROUNDS), "--n", str(N), "--steps", str(_steps(name)), "--out", str(tmp_path),
                       "--no-record")
    sc = _scenario(name)
    topo = build_topology(ConsensusConfig(topology="ring", rounds=ROUNDS), N, sc.x0, sc.seed)
    # The agents learn the public parameters by consensus (to ~1e-14), the twin exactly.
    _check(tmp_path, summary, simulate_informed(sc, ConsensusEstimator(topo, None)), 1e-9)


def test_predicted_mode_refuses_factors_that_change_mid_run(tmp_path: Path) -> None:
    from tests_agents_procs import Forked

    run = Forked("run", "attack-dos", "--mode", "predicted", "--n", str(N), "--out", str(tmp_path))
    try:
        code, _, err = run.wait(60)
    finally:
        run.close()
    assert code == 2 and "--mode" in err and "mid-run" in err


def test_consensus_with_enough_rounds_matches_the_broadcast_run(tmp_path: Path) -> None:
    """Issue 9's acceptance run: sub-populations by consensus, 60 Chebyshev rounds on a ring."""
    common = ("leader-follower", "--n", "20", "--no-record")
    b = run_json("run", *common, "--out", str(tmp_path / "b"))
    c = run_json("run", *common, "--mode", "consensus", "--topology", "ring", "--rounds", "60",
                 "--accel", "chebyshev", "--out", str(tmp_path / "c"))
    assert b["status"] == c["status"] == "finished"
    assert c["cost"] == pytest.approx(b["cost"], rel=1e-6)


def test_constrained_sub_populations_by_consensus_keep_every_constraint(tmp_path: Path) -> None:
    c = run_json("run", "leader-follower-constrained", "--n", "12", "--mode", "consensus",
                 "--topology", "ring", "--rounds", "30", "--accel", "chebyshev", "--no-record",
                 "--out", str(tmp_path))
    assert c["status"] == "finished" and c["max_violation"] == 0.0
