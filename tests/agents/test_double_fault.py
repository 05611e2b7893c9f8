"""Two faults in one step (issue: an agent and the server killed at the same step sent the
restarted server back to step 0: the restarted agent, which had no Params yet, registered at
step -1, and the server resumed at the earliest registration; it then re-stepped 0..k with the
agents' current states, each step a timeout long, and the history check found ``duplicate``
violations). A small matrix of same-step faults, broadcast and consensus: each run equals its
fault-free reference, its history check is clean, no agent is late, and the run directory holds
the five kinds at its top and one journal per process under ``state/``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import run_json

from deepteams.broker.analysis import analyze
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

N, T = 6, 20
TOP = {"summary.json", "trajectory.npz", "layout.json", "pids.json", "state"}


def _check(summary: dict, out: Path, ref_x: np.ndarray, killed_agents: int) -> None:
    assert summary["status"] == "finished", summary.get("error")
    # The harm: every re-stepped step a timeout long, every agent late at each (52 and more of
    # them). A killed agent may be late once or twice while it restarts under load.
    late = [f for f in summary["faults"] if f["kind"] == "agent late"]
    assert len(late) <= 2 * killed_agents, late[:3]
    with np.load(out / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref_x, rtol=0, atol=1e-9)
    res = analyze(out)
    assert res["consistency"]["violations"] == 0, res["consistency"]
    assert res["missing"] == 0 and res["states_missing"] == 0
    top = {p.name for p in out.iterdir()}
    assert top >= TOP and all(n in TOP or (n.startswith("run.") and n.endswith(".mcap")) for n in top), top
    assert 0 < len(list((out / "state").iterdir())) <= N + 3


@pytest.mark.parametrize("nemesis", [
    "kill-agent=2@8,kill-server@8",
    "kill-agent=2@8,kill-recorder@8",
    "kill-server@8,kill-recorder@8",
    "kill-agent=1@8,kill-agent=4@8,kill-server@8",
])
def test_same_step_faults_in_broadcast_are_exact_and_clean(nemesis: str, tmp_path: Path) -> None:
    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", str(T),
                       "--out", str(tmp_path), "--nemesis", nemesis)
    ref = simulate(load("example1-constrained", overrides={"team.n": N, "team.T": T}))
    _check(summary, tmp_path, ref.x, nemesis.count("kill-agent"))
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-9)
    if "kill-server" in nemesis:  # the new server resumed where the team was, not at step 0
        events = summary["server"]["events"]
        assert any(e["kind"] == "resumed" and e["step"] >= 7 for e in events), events


def test_same_step_faults_in_consensus_equal_the_fault_free_run(tmp_path: Path) -> None:
    common = ["run", "example1-constrained", "--n", str(N), "--steps", str(T), "--mode", "consensus",
              "--topology", "ring", "--rounds", "4"]
    clean = run_json(*common, "--out", str(tmp_path / "clean"))
    with np.load(tmp_path / "clean" / "trajectory.npz") as f:
        ref_x = f["x"].copy()
    summary = run_json(*common, "--out", str(tmp_path / "faults"),
                       "--nemesis", "kill-agent=1@8,kill-agent=2@8,kill-recorder@8")
    _check(summary, tmp_path / "faults", ref_x, 2)
    assert summary["cost"] == pytest.approx(clean["cost"], rel=1e-9)
