"""System tests: sub-populations (Section 4A) over real agent processes and the cloud server.

``deepteams run --mode broadcast`` must reproduce ``deepteams solve`` (simulate_populations,
decomposed) to 1e-9 in the trajectories, for the LQ and the receding-horizon versions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import Forked, run_json

from deepteams.agents.summary import server_report
from deepteams.common.model.populations import parse_populations, population_public
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

N = 7


@pytest.mark.parametrize("name", ["leader-follower", "leader-follower-constrained"])
def test_broadcast_reproduces_simulate_populations(name: str, tmp_path: Path) -> None:
    summary = run_json("run", name, "--mode", "broadcast", "--n", str(N), "--out", str(tmp_path),
                       "--no-progress", timeout=60)
    assert summary["status"] == "finished" and summary["agents_reporting"] == N
    assert summary["dropped"] == 0 and summary["stragglers"] == 0
    sc = load(name, overrides={"team.n": N})
    ref = simulate(sc, "decomposed")  # dispatches to simulate_populations
    assert ref.extra["populations"] == 2
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["u"], ref.u, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["xbar"], ref.xbar, rtol=0, atol=1e-9)
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    assert summary["max_violation"] == pytest.approx(ref.max_violation, abs=1e-12)
    assert summary["max_slack"] == pytest.approx(ref.max_slack, abs=1e-9)
    assert summary["deep_error"] <= 1e-12  # every agent acted on the deep state the server sent
    # The server published the population parameters it computed from the registrations.
    model = parse_populations(sc)
    want = population_public(model, model.alpha, model.gamma, sc.r).to_vector()
    broker = server_report(tmp_path)
    assert broker["params"]["pop"] == want.tolist()
    if sc.constraints is not None:
        assert np.abs(ref.u).max() == pytest.approx(sc.constraints.u_max.max())  # a box is active


@pytest.mark.parametrize(("args", "match"), [
    (("leader-follower", "--method", "paper"), "decomposed"),
    (("cohesive", "--method", "paper"), "decomposed controller only"),
    (("leader-follower", "--mode", "consensus", "--method", "paper", "--rounds", "2"), "decomposed"),
])
def test_what_the_runtime_cannot_run_is_refused_before_any_process(args: tuple, match: str) -> None:
    run = Forked("run", *args, "--n", str(N), "--json")
    try:
        code, _, err = run.wait(timeout=30)
        assert code == 2, err[-2000:]
        assert match in err
        assert run.leftovers() == []
    finally:
        run.close()
