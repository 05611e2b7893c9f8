"""Problem 1 in process against the open-loop oracle of tests/agents/oracles.py.

The decomposed solution (Theorem 1, exact gauge) and the centralized joint LQ both run on
common/control/riccati.py, so comparing them with each other cannot see a mistake in the recursion
itself. The oracle solves the whole joint trajectory as one sparse KKT system from the cost as
written, with no Riccati recursion and no gauge. A plant that is neither symmetric nor
diagonal, so that a missing transpose shows.
"""

from __future__ import annotations

import numpy as np
import pytest
from oracles import joint_lq_open_loop

from deepteams.common.model.scenario import load, load_text
from deepteams.common.simulate import simulate

COUPLED = """
name = "lq-oracle"
seed = 7

[team]
n = 6
T = 14

[dynamics]
A = [[1.0, 0.3], [-0.2, 0.8]]
B = [[0.6, 0.1], [0.0, 1.0]]

[cost]
local_reference = "deep_state"
Q = [[4.0, 1.0], [1.0, 2.0]]
R = [[2.0, 0.3], [0.3, 1.0]]
Qbar = [[1.0, 0.0], [0.0, 0.5]]
s = [1.5, -1.0]

[agents]
alpha = [1.0, 0.4, 0.7, 1.3, 0.9, 0.5]
gamma = "alpha"
x0 = { uniform = [[-1.0, -1.0], [1.0, 1.0]] }
"""


def _scenarios():
    return {"coupled": load_text(COUPLED),
            "example1": load("example1", overrides={"team.n": 8, "team.T": 20})}


@pytest.mark.parametrize("name", ["coupled", "example1"])
@pytest.mark.parametrize("method", ["decomposed", "centralized"])
def test_lq_follows_the_open_loop_oracle(name: str, method: str) -> None:
    sc = _scenarios()[name]
    x_opt, u_opt, cost_opt = joint_lq_open_loop(sc)
    res = simulate(sc, method)
    np.testing.assert_allclose(res.u, u_opt, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.x, x_opt, rtol=0, atol=1e-8)
    assert res.cost == pytest.approx(cost_opt, rel=1e-9)
