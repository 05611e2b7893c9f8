"""System tests: multiple features and soft structural constraints (Section 4B) over real processes.

``deepteams run --mode broadcast`` must reproduce ``deepteams solve`` (simulate_features /
simulate_structural, decomposed) to 1e-9 in the trajectories.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import run_json

from deepteams.agents.summary import server_report
from deepteams.common.model.features import feature_public
from deepteams.common.model.scenario import load
from deepteams.common.model.structural import runtime_problem
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

N = 6


@pytest.mark.parametrize("name", ["cohesive", "structural"])
def test_broadcast_reproduces_simulate_features(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--mode", "broadcast", "--n", str(N), "--out", str(tmp_path),
                       "--no-progress", timeout=60)
    assert summary["status"] == "finished" and summary["agents_reporting"] == N
    assert summary["dropped"] == 0 and summary["stragglers"] == 0
    sc = load(name, overrides={"team.n": N})
    ref = simulate(sc, "decomposed")  # dispatches to simulate_features / simulate_structural
    assert len(ref.extra["global_sizes"]) >= 2
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["u"], ref.u, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["xbar"], ref.xbar, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)  # the true (untruncated) cost
    assert summary["max_violation"] == 0.0
    assert summary["deep_error"] <= 1e-12  # every agent acted on the deep state the server sent
    # The server published the feature aggregates it computed from the registered loadings.
    prob = runtime_problem(sc)
    want = feature_public(prob.features()[0], sc.gamma, sc.r).to_vector()
    broker = server_report(tmp_path)
    np.testing.assert_allclose(broker["params"]["feat"], want, rtol=0, atol=1e-15)
