"""Grouped agents (--agents-per-process): K agents in one process reproduce deepteams solve."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deepteams.agents.group import groups
from deepteams.common.errors import ConfigError
from deepteams.common.model.scenario import load
from deepteams.common.runtime.views import result_of
from deepteams.common.simulate import simulate

pytestmark = pytest.mark.processes


def test_groups_cover_the_agents_in_order() -> None:
    assert groups(7, 3) == [[0, 1, 2], [3, 4, 5], [6]]
    assert groups(2, 1) == [[0], [1]]
    with pytest.raises(ConfigError):
        groups(3, 0)


@pytest.mark.parametrize(("name", "n", "K"), [("example1-constrained", 12, 12), ("leader-follower", 10, 4)])
def test_a_router_and_grouped_agents_reproduce_solve(tmp_path: Path, name: str, n: int, K: int) -> None:
    import subprocess
    import sys

    sc = load(name, overrides={"team.n": n, "team.T": 8})
    # In a fresh interpreter: run_grouped_team forks, and this test process may hold Zenoh's
    # threads from earlier tests (a fork is safe only before any session is opened).
    code = (f"import json, numpy as np; from deepteams.agents.group import run_grouped_team; "
            f"from deepteams.common.model.scenario import load; "
            f"res = run_grouped_team(load({name!r}, overrides={{'team.n': {n}, 'team.T': 8}}), {K}, "
            f"{str(tmp_path)!r}, timeout=120); "
            f"np.savez({str(tmp_path / 'res.npz')!r}, x=res['x'], u=res['u']); "
            f"print(json.dumps({{'server': res['server_code'], 'groups': res['group_codes']}}))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    codes = json.loads(p.stdout.strip().splitlines()[-1])
    assert codes["server"] == 0 and set(codes["groups"]) == {0}, codes
    with np.load(tmp_path / "res.npz") as z:
        res = {"x": z["x"], "u": z["u"]}
    ref = simulate(sc)
    # One group: its partial is the server's sum in agent order, bit for bit; several: the
    # partials' sum, another order of the same additions.
    tol = 0.0 if n == K else 1e-12
    np.testing.assert_allclose(res["x"], ref.x, rtol=0, atol=tol)
    np.testing.assert_allclose(res["u"], ref.u, rtol=0, atol=tol)
    for i in range(n):  # every agent's row of its group's result
        got = result_of(tmp_path, i)
        meta = got["meta"]
        assert meta["agent"] == i and meta["status"] == "finished" and meta["steps"] == sc.T
        a = i - i % K
        b = min(a + K, n) - 1
        assert meta["agents"] == [a, b]
        # A batched group speaks on its own keys only: one batch per step, not a state per agent.
        keys = set(meta["per_key"]) if i == a else set()
        assert all(f"/group/{a}-{b}/" in k for k in keys)
        if i == a:
            assert meta["per_key"][f"deepteams/grouped/group/{a}-{b}/batch"]["messages"] == sc.T


def test_run_agents_per_process_is_exact_and_a_killed_group_restarts(tmp_path: Path) -> None:
    """deepteams run --agents-per-process: the supervisor's groups, one of them killed."""
    from tests_agents_procs import run_json

    summary = run_json("run", "example1-constrained", "--n", "40", "--steps", "30",
                       "--agents-per-process", "10", "--nemesis", "kill-agent=13@10", "--out", str(tmp_path))
    assert summary["status"] == "finished" and summary["recording"]["complete"]
    (crash,) = summary["faults"]
    assert crash["who"] == "agents 10-19" and crash["action"] == "restarted"
    pids = json.loads((tmp_path / "pids.json").read_text())["agents"]
    assert len({pids[str(i)] for i in range(40)}) == 4
    ref = simulate(load("example1-constrained", overrides={"team.n": 40, "team.T": 30}))
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)


def test_secure_batched_groups_are_exact_and_one_identity_each(tmp_path: Path) -> None:
    """deepteams run --secure --agents-per-process: a certificate per group, the router's access
    control per group, the run equal to solve and the recording complete."""
    from tests_agents_procs import run_json

    summary = run_json("run", "example1-constrained", "--n", "12", "--steps", "10", "--secure",
                       "--agents-per-process", "4", "--out", str(tmp_path))
    assert summary["status"] == "finished" and summary["recording"]["complete"], summary
    assert summary["dropped"] == 0
    assert {p.name for p in (tmp_path / "certs").glob("group-*.pem")} == \
        {"group-0-3.pem", "group-4-7.pem", "group-8-11.pem"}
    ref = simulate(load("example1-constrained", overrides={"team.n": 12, "team.T": 10}))
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f["u"], ref.u, rtol=0, atol=1e-9)


def test_batched_groups_through_a_time_varying_attack_are_exact(tmp_path: Path) -> None:
    """New factors mid-run: each group registers its new loadings with the batch of the phase's
    first step; the server checks that batch's partial only against the new loadings (a batch
    that comes before them waits), so no batch is dropped and the run equals solve."""
    from tests_agents_procs import run_json

    summary = run_json("run", "attack-timevarying", "--n", "12", "--steps", "40", "--agents-per-process", "5",
                       "--out", str(tmp_path))
    assert summary["status"] == "finished" and summary["recording"]["complete"], summary
    assert summary["dropped"] == 0 and summary["stragglers"] == 0, summary["server"]["drop_reasons"]
    ref = simulate(load("attack-timevarying", overrides={"team.n": 12, "team.T": 40}))
    assert len(ref.x) == 40 and load("attack-timevarying", overrides={"team.T": 40}).phase_starts[1:]
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)


def test_batched_groups_survive_server_group_and_recorder_kills_exactly(tmp_path: Path) -> None:
    """A restarted server learns of the groups again from their rejoins (whose batches may come
    before their registrations: the new server's subscriptions reach a group one key at a
    time); before batches waited for a registration, this run straggled a group at the resumed
    step and ended inexact with 3 different aggregates of one step in the recording."""
    import subprocess
    import sys

    from tests_agents_procs import run_json

    summary = run_json("run", "example1-constrained", "--n", "12", "--steps", "30",
                       "--agents-per-process", "4", "--out", str(tmp_path),
                       "--nemesis", "kill-server@10,kill-agent=5@15,kill-recorder@20")
    assert summary["status"] == "finished" and summary["recording"]["complete"], summary
    assert {f["who"] for f in summary["faults"]} >= {"server", "agents 4-7", "recorder"}, summary["faults"]
    assert summary["stragglers"] == 0 and summary["dropped"] == 0, summary["server"]["drop_reasons"]
    ref = simulate(load("example1-constrained", overrides={"team.n": 12, "team.T": 30}))
    with np.load(tmp_path / "trajectory.npz") as f:
        np.testing.assert_allclose(f["x"], ref.x, rtol=0, atol=1e-9)
    a = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "analyze", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=120)
    got = json.loads(a.stdout)
    assert got["states_missing"] == 0 and got["consistency"]["violations"] == 0, got["consistency"]


def test_consensus_groups_equal_one_process_per_peer_and_a_killed_group_restarts(tmp_path: Path) -> None:
    """--mode consensus --agents-per-process K: K peers a process (a thread, a session, an
    endpoint and a journal each, consensus.node.run_nodes), the rounds unchanged: the trajectory
    is the one-process-per-peer run's, also with a group killed and restarted mid-run."""
    from tests_agents_procs import run_json

    common = ["example1-constrained", "--mode", "consensus", "--topology", "ring", "--rounds", "6",
              "--n", "8", "--steps", "30"]
    one = run_json("run", *common, "--out", str(tmp_path / "one"))
    assert one["status"] == "finished" and one["recording"]["complete"], one
    grouped = run_json("run", *common, "--agents-per-process", "4", "--nemesis", "kill-agent=5@12",
                       "--out", str(tmp_path / "grouped"))
    assert grouped["status"] == "finished" and grouped["recording"]["complete"], grouped
    (crash,) = grouped["faults"]
    assert crash["who"] == "agents 4-7" and crash["action"] == "restarted", crash
    pids = json.loads((tmp_path / "grouped" / "pids.json").read_text())["agents"]
    assert len(set(pids.values())) == 2
    with np.load(tmp_path / "one" / "trajectory.npz") as a, \
            np.load(tmp_path / "grouped" / "trajectory.npz") as b:
        np.testing.assert_allclose(b["x"], a["x"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(b["u"], a["u"], rtol=0, atol=1e-9)
