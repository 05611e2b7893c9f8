"""Problems 3 and 4 combined by Theorems 2 and 3: feasibility for Problem 2, and the LQ limit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepteams.common.model.generate import random_scenario, random_tables
from deepteams.common.model.scenario import from_dict, load
from deepteams.common.simulate import simulate

_PROPERTY = settings(max_examples=150, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("bounds", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), lam=st.floats(0.1, 0.9))
@_PROPERTY
def test_combination_meets_every_constraint_of_problem2(bounds, seed, n, lam) -> None:
    sc = random_scenario(seed, n=n, T=8, H=4, lam=lam, constrained=bounds,
                         recursively_feasible=True)
    res = simulate(sc, "decomposed")
    assert res.max_slack <= 1e-7  # the QPs stayed feasible, so the theorem applies...
    assert res.max_violation <= 1e-7  # ...and Problem 2's constraints hold at every step


@pytest.mark.parametrize("bounds", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6))
@_PROPERTY
def test_action_constraints_hold_for_any_dynamics(bounds, seed, n) -> None:
    # Without state constraints the QPs are always feasible, even for unstable A.
    tables = random_tables(np.random.default_rng(seed), n=n, T=8, H=4, constrained=bounds)
    c = tables["constraints"]
    for key in ("x_min", "x_max", "xbar_min", "xbar_max"):
        c.pop(key)
    res = simulate(from_dict(tables), "decomposed")
    assert res.max_slack == 0.0
    assert res.max_violation <= 1e-8


def test_infeasible_state_constraints_are_reported_not_fatal() -> None:
    # An unstable plant with tiny actions cannot stay in its box: the run must finish and say so.
    tables = random_tables(np.random.default_rng(3), n=5, T=15, constrained="theorem2")
    res = simulate(from_dict(tables), "decomposed")
    assert res.max_slack > 0
    assert res.max_violation > 0
    assert np.isfinite(res.cost)


@pytest.mark.parametrize("name", ["example1-constrained", "example1-constrained-attacked"])
def test_example1_constrained_respects_bounds(name: str) -> None:
    sc = load(name, overrides={"team.n": 20})
    res = simulate(sc, "decomposed")
    assert res.max_violation == 0.0
    assert np.abs(res.u).max() <= 0.2 + 1e-9
    np.testing.assert_allclose(res.xbar[-1], [2.0, 2.0], atol=0.05)


def test_rhc_with_full_horizon_and_inactive_constraints_is_lq() -> None:
    base = load("example1", overrides={"team.n": 10, "team.T": 30})
    lq = simulate(base, "decomposed")
    tables_text = base.source + "\n[constraints]\nu_min = [-50.0, -50.0]\nu_max = [50.0, 50.0]\n" \
        "[rhc]\nH = 30\nlambda = 0.5\n"
    from deepteams.common.model.scenario import load_text

    rhc_sc = load_text(tables_text, overrides={"team.n": 10, "team.T": 30})
    rhc = simulate(rhc_sc, "decomposed")
    np.testing.assert_allclose(rhc.x, lq.x, atol=1e-7)
    assert rhc.cost == pytest.approx(lq.cost, rel=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_centralized_rhc_is_feasible_and_no_worse(seed: int) -> None:
    sc = random_scenario(seed, n=4, T=8, H=4, constrained="theorem2", recursively_feasible=True)
    dec = simulate(sc, "decomposed")
    cen = simulate(sc, "centralized")
    assert cen.max_violation <= 1e-7
    # The decomposed boxes are a subset of Problem 2's feasible set: the joint RHC, optimizing
    # over all of it, does at least as well (up to the receding-horizon approximation).
    assert cen.cost <= dec.cost * (1 + 1e-6) + 1e-9
