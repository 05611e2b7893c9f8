"""Permanent loss of an agent over real processes (``deepteams run --on-loss continue|fail``).

An agent killed with its ``--restarts`` used up leaves the team: the cloud server removes it from
the earliest step it has not broadcast, as a new phase (n, mu, alphabar and the bounds of the
agents left), and the run finishes. Before the loss the team's trajectory is ``deepteams solve``'s;
after it, that of the in-process simulator run with the agent removed from that step
(TeamStructure.simulate_losses, the same scenario with the present set). ``--on-loss fail`` keeps
the old behaviour: the run fails.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import Forked, run_json

from deepteams.agents.summary import server_report
from deepteams.broker.analysis import analyze
from deepteams.common.model.scenario import load
from deepteams.common.runtime.journal import read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import result_npz
from deepteams.common.simulate import simulate
from deepteams.common.structures import structure_of

pytestmark = pytest.mark.processes

NAME, N, T, LOST = "example1-constrained", 8, 24, 3


def _check_exact(summary: dict, out: Path) -> int:
    """The run equals solve before the loss and the reference with the agent removed after it;
    returns the step the agent left the team from."""
    sc = load(NAME, overrides={"team.n": N, "team.T": T})
    (k,) = {int(s) for i, s in summary["removed"].items() if int(i) == LOST}
    assert 0 < k < T and summary["removed"] == {str(LOST): k}
    assert summary["phases"] == [{"step": 0, "epoch": 0, "n": N}, {"step": k, "epoch": 1, "n": N - 1}]
    solve = simulate(sc)
    ref = structure_of(sc).simulate_losses({LOST: k})
    with np.load(out / "trajectory.npz") as f:
        x, u, present, xbar = f["x"], f["u"], f["present"], f["xbar"]
    assert present[:k].all() and not present[k:, LOST].any() and present[:, np.arange(N) != LOST].all()
    # Before the loss: deepteams solve, every agent (the lost one's last action aside, below).
    np.testing.assert_allclose(x[:k], solve.x[:k], rtol=0, atol=1e-9)
    np.testing.assert_allclose(u[:k - 1], solve.u[:k - 1], rtol=0, atol=1e-9)
    # After it: the in-process team without agent LOST from step k on.
    assert np.isnan(x[k:, LOST]).all()
    np.testing.assert_allclose(x[present], ref.x[present], rtol=0, atol=1e-9)
    keep = present.copy()
    keep[k - 1, LOST] = False
    np.testing.assert_allclose(u[keep], ref.u[keep], rtol=0, atol=1e-9)
    np.testing.assert_allclose(xbar, ref.xbar, rtol=0, atol=1e-9)
    assert np.abs(x[k:, :][present[k:]] - solve.x[k:][present[k:]]).max() > 1e-6  # the loss did matter
    # Its action at its last step in the team: recorded in its checkpoint, or none (killed first).
    last = u[k - 1, LOST]
    assert np.array_equal(last, np.zeros(sc.d_u)) or np.allclose(last, ref.u[k - 1, LOST], rtol=0, atol=1e-9)
    ref_u = ref.u.copy()
    ref_u[k - 1, LOST] = last
    st = structure_of(sc)
    assert summary["cost"] == pytest.approx(st.losses_cost(ref.x, ref_u, {LOST: k}), rel=1e-9)
    assert summary["max_violation"] == 0.0
    return k


def test_a_lost_agent_is_removed_as_a_new_phase_and_the_run_equals_the_reference(tmp_path: Path) -> None:
    summary = run_json("run", NAME, "--n", str(N), "--steps", str(T), "--restarts", "0", "--period", "0.05",
                       "--nemesis", f"kill-agent={LOST}@8", "--out", str(tmp_path))
    assert summary["status"] == "finished", summary.get("error")
    assert summary["agent_status"] == {"finished": N - 1}
    k = _check_exact(summary, tmp_path)
    (fault,) = summary["faults"]
    assert fault["kind"] == "agent crash" and fault["who"] == f"agent {LOST}" and fault["action"] == "removed"
    assert fault["removed_from_step"] == k and fault["recovered_after_s"] is not None
    journaled = read_journal(RunDir(tmp_path).supervisor).fact_json("faults")
    assert journaled == summary["faults"]
    for i in range(N):  # the agents left acted on the Params of the new phase
        if i != LOST:
            with result_npz(tmp_path, i) as z:
                meta = json.loads(str(z["meta"]))
            assert (meta["epoch"], meta["team_n"]) == (1, N - 1)
    # The history check finds nothing wrong: the lost agent's later states are absent, not missing.
    res = analyze(tmp_path)
    assert res["consistency"]["violations"] == 0, res["consistency"]
    assert any(e["kind"] == "removed" and e["agent"] == LOST and e["step"] == k for e in res["events"])


def test_the_removal_survives_a_restart_of_the_cloud_server(tmp_path: Path) -> None:
    """Agent 3 is killed twice (one restart), then the server: the new server keeps the removal."""
    summary = run_json("run", NAME, "--n", str(N), "--steps", str(T), "--restarts", "1", "--period", "0.05",
                       "--nemesis", f"kill-agent={LOST}@4,kill-agent={LOST}@8,kill-server@15",
                       "--out", str(tmp_path), "--no-record")
    assert summary["status"] == "finished", summary.get("error")
    kinds = [(f["kind"], f["action"]) for f in summary["faults"] if f["kind"] != "agent late"]
    assert kinds == [("agent crash", "restarted"), ("agent crash", "removed"), ("server crash", "restarted")]
    k = _check_exact(summary, tmp_path)
    assert k < 15  # removed before the server's restart, which resumed with n = N - 1
    events = server_report(tmp_path)["events"]
    assert any(e["kind"] == "resumed" for e in events)


def test_on_loss_fail_fails_the_run_as_before(tmp_path: Path) -> None:
    run = Forked("run", NAME, "--n", str(N), "--steps", str(T), "--restarts", "0", "--period", "0.05",
                   "--on-loss", "fail", "--nemesis", f"kill-agent={LOST}@8", "--out", str(tmp_path),
                   "--json", "--no-record")
    try:
        code, out, _ = run.wait(120)
        summary = json.loads(out)
        assert code == 1 and summary["status"] == "failed" and summary["cost"] is None
        assert f"agent {LOST} exited with code -9" in summary["error"]
        assert [f["action"] for f in summary["faults"]] == ["run failed"]
        assert summary["removed"] == {}
        assert run.leftovers() == []
    finally:
        run.close()


@pytest.mark.parametrize("mode", ["consensus", "predicted"])
def test_continue_is_refused_where_no_server_can_announce_a_new_phase(mode: str, tmp_path: Path) -> None:
    extra = ["--rounds", "3"] if mode == "consensus" else []
    run = Forked("run", NAME, "--n", "4", "--steps", "5", "--mode", mode, *extra, "--on-loss", "continue",
                   "--out", str(tmp_path))
    try:
        code, _, err = run.wait(60)
        assert code == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "--on-loss" in lines[0] and "broadcast" in lines[0], err
    finally:
        run.close()
