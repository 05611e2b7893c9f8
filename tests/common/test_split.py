"""The announced split (rhc.bounds = "announced", docs/split.md): the same guarantee as
Theorems 2 and 3, with each agent's local problem given the rest of its own box per step."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepteams.common.control.bounds import check_guarantee
from deepteams.common.control.controller import AgentController
from deepteams.common.control.gauge import deep
from deepteams.common.errors import ConfigError
from deepteams.common.model.generate import random_tables
from deepteams.common.model.scenario import from_dict, load
from deepteams.common.simulate import public_of, simulate

_MANY = settings(max_examples=300, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])
_SOME = settings(max_examples=60, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])


def announced(tables: dict, lam: float | None = None) -> dict:
    rhc = {**tables["rhc"], "bounds": "announced"}
    if lam is not None:
        rhc["lambda"] = lam
    return {**tables, "rhc": rhc}


def _random(theorem: str, seed: int, n: int, lam: float, **kw):
    tables = random_tables(np.random.default_rng(seed), n=n, T=8, H=4, lam=lam,
                           constrained=theorem, recursively_feasible=True, **kw)
    return from_dict(announced(tables))


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), lam=st.floats(0.02, 0.9))
@_MANY
def test_announced_meets_every_constraint_of_problem2(theorem, seed, n, lam) -> None:
    """300 random scenarios per theorem: binding state boxes, mu != 1, signed factors (theorem3).

    No QP is infeasible (an InfeasibleError would fail the run), every QP stays inside its
    boxes (slack), and the combination meets Problem 2 at every step.
    """
    sc = _random(theorem, seed, n, lam)
    res = simulate(sc, "decomposed")
    assert res.max_slack <= 1e-7
    assert res.max_violation <= 1e-9


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), lam=st.floats(0.02, 0.9))
@_SOME
def test_announced_action_constraints_hold_for_any_dynamics(theorem, seed, n, lam) -> None:
    # Without state constraints every local action box contains 0: no QP can be infeasible,
    # even for unstable A; the projection on the own box makes the bound exact.
    tables = random_tables(np.random.default_rng(seed), n=n, T=8, H=4, lam=lam, constrained=theorem)
    for key in ("x_min", "x_max", "xbar_min", "xbar_max"):
        tables["constraints"].pop(key)
    res = simulate(from_dict(announced(tables)), "decomposed")
    assert res.max_slack == 0.0
    assert res.max_violation == 0.0 or res.max_violation <= 1e-15


def test_state_bounds_bind_in_the_random_scenarios() -> None:
    """The property above is about constrained runs: the boxes are reached."""
    touched = 0
    for seed in range(10):
        sc = _random("theorem2", seed, 5, 0.1)
        res = simulate(sc, "decomposed")
        c = sc.constraints
        gap = np.minimum(c.x_max - res.x, res.x - c.x_min).min()
        touched += gap <= 1e-6 * float(np.abs(c.x_max).max())
    assert touched >= 5


@pytest.mark.parametrize("bounds", ["announced", "tight"])
def test_announced_is_exact_row_by_row(bounds: str) -> None:
    """The agents' law (AgentController, what every process runs) gives the simulator's
    actions to the last bit: broadcast runs reproduce ``deepteams solve``."""
    tables = random_tables(np.random.default_rng(11), n=5, T=10, H=4, constrained="theorem3",
                           recursively_feasible=True)
    if bounds == "tight":  # deep boxes that bind: the public caps matter (tests/common/test_tight.py)
        c = tables["constraints"]
        for var, f in (("x", 0.5), ("u", 0.3)):
            c[f"{var}bar_min"] = [f * v for v in c[f"{var}_min"]]
            c[f"{var}bar_max"] = [f * v for v in c[f"{var}_max"]]
    sc = from_dict({**tables, "rhc": {**tables["rhc"], "bounds": bounds, "lambda": 0.1}})
    ref = simulate(sc, "decomposed")
    public = public_of(sc)
    ctrls = [AgentController(sc, public, "decomposed", float(sc.alpha[i]), float(sc.gamma[i]),
                             sc.r[i], agent=i) for i in range(sc.n)]
    for k in range(sc.T):
        xbar = deep(ref.x[k], sc.alpha)
        u = np.stack([c.agent_action(k, ref.x[k, i], xbar) for i, c in enumerate(ctrls)])
        assert np.array_equal(u, ref.u[k]), k


def test_example1_constrained_within_two_percent_of_centralized() -> None:
    sc = load("example1-constrained", overrides={"rhc.bounds": "announced", "rhc.lambda": 0.1})
    paper = simulate(load("example1-constrained", overrides={"rhc.bounds": "theorem2",
                                                              "rhc.lambda": 0.5}))
    new = simulate(sc)
    cen = simulate(sc, "centralized")
    assert new.max_violation == 0.0 and new.max_slack == 0.0
    assert new.cost <= 1.02 * cen.cost
    assert paper.cost > 1.08 * cen.cost  # the paper's split, for the record (issue 13: +9.0 %)


def test_the_global_box_and_the_own_boxes() -> None:
    sc = load("example1-constrained", overrides={"rhc.bounds": "announced", "rhc.lambda": 0.25})
    boxes = check_guarantee(sc)
    np.testing.assert_allclose(boxes.global_u[1], [0.15, 0.15])  # (1 - lambda) |u| <= 0.2
    lo, hi = boxes.own_u.of(1.0)
    np.testing.assert_allclose(hi, [0.2, 0.2])  # no deep action bound: the own box is the box


def test_deep_bounds_are_shared_by_kappa() -> None:
    """A tight deep box: each agent's own box carries kappa_i times it, whatever the sign of
    kappa_i, and the deep state keeps it although no agent sees the others."""
    for theorem, seed in (("theorem2", 4), ("theorem3", 4)):
        tables = random_tables(np.random.default_rng(seed), n=6, T=10, H=4, constrained=theorem,
                               recursively_feasible=True)
        c = tables["constraints"]
        c["xbar_min"] = [0.3 * v for v in c["x_min"]]
        c["xbar_max"] = [0.3 * v for v in c["x_max"]]
        c["ubar_min"] = [0.3 * v for v in c["u_min"]]
        c["ubar_max"] = [0.3 * v for v in c["u_max"]]
        sc = from_dict(announced(tables, 0.1))
        boxes = check_guarantee(sc)
        kappa = sc.alpha / (sc.gamma * float(np.mean(sc.alpha**2 / sc.gamma)))
        lo, hi = boxes.own_x.of(kappa)
        assert (hi < sc.constraints.x_max[None, :]).any()  # the deep share is what binds there
        assert (np.sign(kappa) < 0).any() == (theorem == "theorem3")
        res = simulate(sc)
        assert res.max_slack <= 1e-7
        assert res.max_violation <= 1e-9


def test_refusals_say_why() -> None:
    tables = random_tables(np.random.default_rng(1), n=4, T=6, H=3, constrained="theorem2")
    tables["constraints"]["u_min"] = [0.01] * len(tables["constraints"]["u_min"])
    with pytest.raises(ConfigError, match="contain the origin"):
        from_dict(announced(tables))
    # Sub-populations have their own announced split (tests/common/test_populations_split.py).
    sc = load("leader-follower-constrained", overrides={"rhc.bounds": "announced", "team.n": 5})
    res = simulate(sc)
    assert res.max_violation == 0.0 and res.max_slack <= 1e-7
