"""The cloud server's global solution: an agent that takes it acts exactly as one that solves.

In broadcast mode the server solves the global problem once per step and broadcasts its
solution with the deep state (:meth:`GlobalPolicy.solution`); agents take it
(:meth:`GlobalPolicy.take`) instead of solving the same problem n times. Both paths must give
the same action, slack and global plan (which sets the local boxes of the announced split)
to the last bit, at every step including the last ones, where the horizon shrinks.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.common.model.scenario import load
from deepteams.common.structures import structure_of


def _controllers(name: str, T: int = 14):
    sc = load(name, overrides={"team.n": 6, "team.T": T})
    st = structure_of(sc)
    members = [st.member(i, 0) for i in range(sc.n)]
    C = np.array([m.c for m in members]).reshape(sc.n, st.m)
    public = st.public(C, np.array([m.gamma for m in members]), np.array([m.r for m in members]))
    solver = st.law(public, members[0]).ctrl  # the server's copy
    solving = st.law(public, members[3]).ctrl  # an agent that solves (the paper's form)
    taking = st.law(public, members[3]).ctrl  # an agent that takes the server's solution
    return sc, solver, solving, taking


@pytest.mark.parametrize("name", ["example1-constrained", "example1", "example1-constrained-attacked"])
def test_taking_the_servers_solution_is_solving(name: str) -> None:
    sc, solver, solving, taking = _controllers(name)
    rng = np.random.default_rng(3)
    for k in range(sc.T):
        xbar = rng.uniform(-1.5, 1.5, sc.d_x)
        x = rng.uniform(-1.5, 1.5, sc.d_x)
        solution = solver.glob.solution(k, solver.glob.global_action(k, xbar))
        u_solve = solving.agent_action(k, x, xbar)
        u_take = taking.agent_action(k, x, xbar, solution)
        np.testing.assert_array_equal(u_take, u_solve)
        assert taking.last_slack == solving.last_slack
        np.testing.assert_array_equal(taking.last_global, solving.last_global)
        p_solve, p_take = solving.glob.plan, taking.glob.plan
        assert (p_solve is None) == (p_take is None)
        if p_solve is not None:
            np.testing.assert_array_equal(p_take[0], p_solve[0])
            np.testing.assert_array_equal(p_take[1], p_solve[1])


def test_a_solution_of_the_wrong_length_is_refused() -> None:
    sc, solver, _, taking = _controllers("example1-constrained")
    solution = solver.glob.solution(0, solver.glob.global_action(0, np.zeros(sc.d_x)))
    with pytest.raises(ValueError, match="global solution of"):
        taking.agent_action(0, np.zeros(sc.d_x), np.zeros(sc.d_x), solution[:-1])
    with pytest.raises(ValueError, match="for step 12"):  # a horizon of 1 has fewer numbers
        taking.agent_action(sc.T - 2, np.zeros(sc.d_x), np.zeros(sc.d_x), solution)
