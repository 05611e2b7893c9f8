"""Issue 'one owner for durability', done when: after a broadcast run with agent, server and
recorder kills, a grouped run with kills and a consensus run with kills, the run directory's top
holds only summary.json, trajectory.npz, run(.k).mcap, layout.json and pids.json; state/ holds
one journal per process (at most n + 3), and each run equals its fault-free reference (broadcast
and grouped: ``deepteams solve``; consensus: the same run without faults) to 1e-9. A run
directory of the old layout still opens in analyze, replay's reader and plot."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import run_json

from deepteams.agents.cli import main
from deepteams.broker.analysis import analyze
from deepteams.broker.replay import iter_raw
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes

TOP = {"summary.json", "trajectory.npz", "layout.json", "pids.json", "state"}
N, T = 8, 30


def _layout(out: Path, journals: int) -> None:
    top = {p.name for p in out.iterdir()}
    extra = {n for n in top - TOP if not (n.startswith("run.") and n.endswith(".mcap"))}
    assert top >= TOP and "run.mcap" in top and extra == set(), top
    state = sorted(p.name for p in (out / "state").iterdir())
    assert len(state) == journals and all(n.endswith(".jnl") for n in state), state


def _x(out: Path) -> np.ndarray:
    with np.load(out / "trajectory.npz") as z:
        return z["x"].copy()


def test_a_broadcast_run_with_agent_server_and_recorder_kills(tmp_path: Path) -> None:
    summary = run_json("run", "example1-constrained", "--n", str(N), "--steps", str(T),
                       "--out", str(tmp_path),
                       "--nemesis", "kill-agent=2@8,kill-agent=5@12,kill-server@15,kill-recorder@20")
    assert summary["status"] == "finished" and summary["recording"]["complete"]
    _layout(tmp_path, N + 3)  # the agents, the server, the recorder, the supervisor
    ref = simulate(load("example1-constrained", overrides={"team.n": N, "team.T": T}))
    np.testing.assert_allclose(_x(tmp_path), ref.x, rtol=0, atol=1e-9)


def test_a_grouped_run_with_kills(tmp_path: Path) -> None:
    summary = run_json("run", "example1-constrained", "--n", "12", "--steps", str(T),
                       "--out", str(tmp_path), "--agents-per-process", "4",
                       "--nemesis", "kill-agent=5@10,kill-recorder@15")
    assert summary["status"] == "finished" and summary["recording"]["complete"]
    _layout(tmp_path, 3 + 3)  # three groups, one journal each
    ref = simulate(load("example1-constrained", overrides={"team.n": 12, "team.T": T}))
    np.testing.assert_allclose(_x(tmp_path), ref.x, rtol=0, atol=1e-9)


def test_a_consensus_run_with_kills_equals_the_run_without(tmp_path: Path) -> None:
    common = ["run", "example1-constrained", "--n", str(N), "--steps", str(T), "--mode", "consensus",
              "--topology", "ring", "--rounds", "4"]
    clean = run_json(*common, "--out", str(tmp_path / "clean"))
    faulty = run_json(*common, "--out", str(tmp_path / "faults"),
                      "--nemesis", "kill-agent=1@8,kill-agent=6@14,kill-recorder@20")
    assert faulty["status"] == "finished" and faulty["recording"]["complete"]
    _layout(tmp_path / "faults", N + 2)  # no cloud server in consensus mode
    np.testing.assert_allclose(_x(tmp_path / "faults"), _x(tmp_path / "clean"), rtol=0, atol=1e-9)
    assert faulty["cost"] == pytest.approx(clean["cost"], rel=1e-9)
    with np.load(tmp_path / "faults" / "trajectory.npz") as z:  # the estimates, once in xhat.npy
        assert z["xhat"].shape == (T, N, 2) and np.isfinite(z["xhat"]).all()


def test_a_run_directory_of_the_old_layout_still_opens(tmp_path: Path) -> None:
    new = tmp_path / "new"
    summary = run_json("run", "example1-constrained", "--n", "4", "--steps", "10", "--out", str(new))
    old = tmp_path / "old"  # the layout before state/: agents/, broker.json, faults.json at the top
    old.mkdir()
    for name in ("run.mcap", "trajectory.npz", "summary.json", "layout.json", "pids.json"):
        shutil.copy(new / name, old / name)
    (old / "agents").mkdir()
    (old / "faults.json").write_text("[]")
    (old / "broker.json").write_text(json.dumps(summary["server"]))
    res = analyze(old)
    assert res["complete"] and res["cost"] == pytest.approx(summary["cost"], rel=1e-12)
    assert sum(1 for s in iter_raw(old) if s.payload is not None) == res["messages"] > 0
    assert main(["plot", str(old), "--out", str(tmp_path / "old.png")]) == 0
    assert (tmp_path / "old.png").stat().st_size > 0
