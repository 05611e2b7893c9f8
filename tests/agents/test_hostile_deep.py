"""A corrupted aggregate cannot kill an agent: its QP fails, it does not actuate, counts it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from deepteams.common.errors import SolverError
from deepteams.common.model.scenario import load
from deepteams.common.structures import structure_of

SC = load("example1-constrained", overrides={"team.n": 4, "team.T": 10})

# One agent driven by hand on a real (peer, unconnected) Zenoh session, in a fresh interpreter.
SCRIPT = r"""
import json, sys
import numpy as np, zenoh
from deepteams.agents.agent import Agent, AgentOptions
from deepteams.common.runtime.bus import make_config
from deepteams.common.model.scenario import load
from deepteams.common.structures import structure_of
from deepteams.common.wire import CLOUD, Deep, Params

sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 10})
st = structure_of(sc)
with zenoh.open(make_config("peer")) as session:
    a = Agent(AgentOptions(scenario=sc, agent=1, run="qp", connect=[]), session)
    a.on_params(Params(CLOUD, 0, 1, 0, n=sc.n, epoch=0, public=tuple(st.public_of_members(st.members()))))
    X = np.full((st.m, sc.d_x), float(sys.argv[1]))
    a.on_deep(Deep(CLOUD, 0, 2, 0, xbar=tuple(X[0]), X=tuple(X.reshape(-1)), s=(0.0, 0.0), live=4))
    print(json.dumps({"k": a.k, "failures": a.qp_failures, "u": a.u[0].tolist(), "why": a.last_failure}))
"""


def _agent_on(value: float) -> dict:
    p = subprocess.run([sys.executable, "-c", SCRIPT, repr(value)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_the_law_itself_fails_on_a_corrupted_aggregate() -> None:
    """The harm: what used to end the agent process (PIQP_MAX_ITER_REACHED)."""
    st = structure_of(SC)
    law = st.law(st.public_of_members(st.members()), st.member(1))
    with pytest.raises(SolverError, match="MAX_ITER"):
        law.act(0, SC.x0[1], np.full((st.m, SC.d_x), 1e200))


def test_the_agent_survives_it_without_actuation_and_counts_it() -> None:
    bad = _agent_on(1e200)
    assert bad["k"] == 1 and bad["failures"] == 1 and bad["u"] == [0.0, 0.0] and "piqp" in bad["why"]
    good = _agent_on(0.5)  # the same agent on a sane aggregate acts and counts nothing
    assert good["k"] == 1 and good["failures"] == 0 and good["u"] != [0.0, 0.0]
