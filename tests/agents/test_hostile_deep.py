"""A corrupted aggregate, or a deep state for a step outside the run, cannot kill an agent."""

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


# A deep state for a step outside the run, after a silence (rejoin_after = 0: any gap is one),
# handed to one agent and to a batched group of two as their process loop does (handle), then
# what their plants do once the genuine broadcast of step 0 comes.
OUTSIDE = r"""
import json, sys
import numpy as np, zenoh
from deepteams.agents.agent import Agent, AgentOptions
from deepteams.agents.batch import Group
from deepteams.common.errors import ProtocolError
from deepteams.common.runtime.bus import make_config
from deepteams.common.model.scenario import load
from deepteams.common.structures import structure_of
from deepteams.common.wire import CLOUD, Deep, Params, encode

sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 10})
st = structure_of(sc)
params = encode(Params(CLOUD, 0, 1, 0, n=sc.n, epoch=0, public=tuple(st.public_of_members(st.members()))))
X = np.full((st.m, sc.d_x), 0.5)
deep = lambda k: encode(Deep(CLOUD, k, 2, 0, xbar=tuple(X[0]), X=tuple(X.reshape(-1)), s=(0.0, 0.0), live=4))
out = {}
with zenoh.open(make_config("peer")) as session:
    opts = [AgentOptions(scenario=sc, agent=i, run="qp", connect=[], rejoin_after=0.0) for i in (0, 1)]
    for name, m in (("agent", Agent(opts[1], session)), ("group", Group(opts, session, None, None))):
        m.handle("params", params, m.keys.params)
        try:
            m.handle("deep", deep(int(sys.argv[1])), m.keys.deep)
            got = "accepted"
        except ProtocolError as exc:
            got = "refused: " + str(exc)
        except Exception as exc:  # what would end the process: serve() catches only the above
            got = "raised " + type(exc).__name__
        k = m.k
        m.handle("deep", deep(0), m.keys.deep)
        out[name] = {"got": got, "k_after": k, "k_then": m.k}
print(json.dumps(out))
"""


def _outside(step: int) -> dict:
    p = subprocess.run([sys.executable, "-c", OUTSIDE, str(step)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("step", [SC.T, 10**6, -5])
def test_a_deep_state_for_a_step_outside_the_run_is_refused_and_changes_nothing(step: int) -> None:
    for name, got in _outside(step).items():
        assert got["got"].startswith("refused: a deep state for step"), (name, got)
        assert got["k_after"] == 0 and got["k_then"] == 1, (name, got)  # then steps as ever
