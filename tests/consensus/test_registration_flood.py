"""Registration by flooding: every consensus peer holds the cloud server's public parameters, bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import run_json

from deepteams.common.scenario import load
from deepteams.common.structures import structure_of
from deepteams.consensus.protocol import ConsensusConfig, build_topology

pytestmark = pytest.mark.processes


@pytest.mark.parametrize(("name", "topology"),
                         [("example1-constrained", "ring"), ("leader-follower", "grid")])
def test_flooded_registration_gives_the_exact_public_parameters(tmp_path: Path, name: str,
                                                                 topology: str) -> None:
    n, T, K = 12, 4, 2
    summary = run_json("run", name, "--n", str(n), "--steps", str(T), "--mode", "consensus",
                       "--topology", topology, "--rounds", str(K), "--out", str(tmp_path))
    assert summary["status"] == "finished"
    sc = load(name, overrides={"team.n": n, "team.T": T})
    st = structure_of(sc)
    want = st.public_of_members([st.member(i, 0) for i in range(n)])
    for i in range(n):
        np.testing.assert_array_equal(np.load(tmp_path / "agents" / f"{i}.public0.npy"), want)
    # Registration takes the graph's diameter of rounds, not hundreds.
    topo = build_topology(ConsensusConfig(topology=topology, rounds=K), n, sc.x0, seed=sc.seed)
    assert topo.registration_rounds == topo.diameter
    rep = json.loads((tmp_path / "recording.json").read_text())
    written = {key: c["written"] for key, c in rep["channels"].items()}
    for i in range(n):
        assert written[f"deepteams/{summary['run']}/agent/{i}/round"] == T * K + topo.diameter
