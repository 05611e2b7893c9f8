"""A batched group's law (agents/batch.py, GroupLaw): row j is agent a + j's own law, to the last bit.

In process, no Zenoh: a group of K rows runs the simulator's vectorized arithmetic
(common/control/local_team.py) on its slice of the team, which for K of a few hundred takes other
branches than one agent's row does (rows_times' column loop instead of add.accumulate, the
stacked box check, the active-set path on many rows at once). Its actions must be those of
the per-agent controllers (AgentController, one row each: an independent reference, each
agent's own process) and of ``deepteams solve`` (all n rows), at every step, in the
constructions with per-agent boxes (announced, tight with its price) and with shared ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.agents.batch import GroupLaw
from deepteams.common.control import rhc
from deepteams.common.control.controller import AgentController
from deepteams.common.control.gauge import deep
from deepteams.common.control.rhc import STATS
from deepteams.common.model.generate import random_tables
from deepteams.common.model.scenario import from_dict
from deepteams.common.simulate import simulate
from deepteams.common.structures import structure_of
from deepteams.common.structures.base import public_of


@pytest.mark.parametrize(("bounds", "lam"), [("announced", 0.1), ("tight", 0.1), ("theorem2", 0.9)])
def test_a_group_of_hundreds_of_rows_is_every_agents_own_law(bounds: str, lam: float) -> None:
    # A random coupled model (Example 1's A = B = I with diagonal weights sums mostly zeros,
    # where any order of the additions gives the same bits) with action boxes that bind.
    n, K, T = 600, 300, 10
    tables = random_tables(np.random.default_rng(7), n=n, T=T, H=5, constrained="theorem2")
    sc = from_dict({**tables, "rhc": {**tables["rhc"], "bounds": bounds, "lambda": lam}})
    st = structure_of(sc)
    members = st.members()
    public = st.public_of_members(members)
    templates = st.templates("decomposed")
    ref = simulate(sc)
    server = st.global_solver(public, members[0], method="decomposed", n=n)
    laws = [GroupLaw(st, public, members[a:a + K], method="decomposed", templates=templates, n=n)
            for a in range(0, n, K)]
    solving = GroupLaw(st, public, members[:K], method="decomposed", templates=templates, n=n)
    assert all(law.fast and law.team is not None for law in laws)
    p = public_of(sc)
    own = [AgentController(sc, p, "decomposed", float(sc.alpha[i]), float(sc.gamma[i]), sc.r[i], agent=i)
           for i in range(n)]
    most = 0  # the most rows one group answered by the active-set path in one step
    for k in range(T):
        X = ref.xbar[k][None, :]
        np.testing.assert_array_equal(ref.xbar[k], deep(ref.x[k], sc.alpha))
        solution = server.solution(k, X)
        us = []
        for law, a in zip(laws, range(0, n, K), strict=True):
            box = STATS.box["local"]
            us.append(law.act(k, ref.x[k, a:a + K], X, solution))
            most = max(most, STATS.box["local"] - box)
        u = np.concatenate(us)
        np.testing.assert_array_equal(u, ref.u[k], err_msg=f"group vs solve, step {k}")
        # A group that solves the global problem itself: the same rows.
        np.testing.assert_array_equal(solving.act(k, ref.x[k, :K], X, None), u[:K])
        for i in range(n):  # each agent's own process: one row, the server's solution taken
            ui = own[i].agent_action(k, ref.x[k, i], ref.xbar[k], solution)
            np.testing.assert_array_equal(ui, u[i], err_msg=f"agent {i}, step {k}")
    # Bounds bound in many rows of one call: the active-set path ran batched (its products have
    # h d_u = 5 d_u columns at the full horizon), past the sizes where rows_times sums with
    # add.accumulate as one agent's row does.
    assert most * 5 * sc.d_u > rhc._ACCUMULATE_MAX, most
