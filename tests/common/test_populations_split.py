"""The announced split for sub-populations (docs/split.md, "Sub-populations"): each agent's own
box B_i = [lo, hi] n kappa_i w_s D, the global plan of its population's deep state subtracted
per step; the same guarantee as Theorems 2/3 on random population scenarios."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepteams.common.errors import ConfigError
from deepteams.common.model.generate import random_tables
from deepteams.common.model.population_laws import (
    check_announced,
    deep_shares,
    population_boxes,
    simulate_populations,
)
from deepteams.common.model.populations import parse_populations, population_public
from deepteams.common.model.scenario import Scenario, from_dict, load

_MANY = settings(max_examples=200, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])
_SOME = settings(max_examples=40, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])


def _spd(rng: np.random.Generator, d: int, lo: float) -> list[list[float]]:
    M = rng.standard_normal((d, d))
    return (M @ M.T / d + lo * np.eye(d)).tolist()


def _tables(seed: int, S: int, n: int, lam: float, theorem: str, stable: bool = True,
            **kw: Any) -> dict[str, Any]:
    """A random scenario split into S populations (as tests/common/test_populations.py builds
    them), solved with the announced split."""
    rng = np.random.default_rng(seed)
    tables = random_tables(rng, n=n, T=8, H=4, lam=lam, constrained=theorem,
                           recursively_feasible=stable, **kw)
    d_x, d_u = len(tables["dynamics"]["A"]), len(tables["dynamics"]["B"][0])
    cuts = np.sort(rng.choice(np.arange(1, n), S - 1, replace=False)) if S > 1 else np.array([], int)
    sizes = np.diff(np.concatenate([[0], cuts, [n]]))
    pops = []
    for s, m in enumerate(sizes):
        if stable:
            Qo, _ = np.linalg.qr(rng.standard_normal((d_x, d_x)))
            A, B = (rng.uniform(0.3, 0.95) * Qo).tolist(), np.eye(d_x).tolist()
        else:
            A = (np.eye(d_x) + 0.3 * rng.standard_normal((d_x, d_x))).tolist()
            B = rng.standard_normal((d_x, d_u)).tolist()
        table = {"name": f"p{s}", "A": A, "B": B, "Q": _spd(rng, d_x, 0.1), "R": _spd(rng, d_u, 0.5)}
        if s < S - 1:
            table["agents"] = int(m)
        pops.append(table)
    tables["populations"] = pops
    tables["rhc"] = {**tables["rhc"], "bounds": "announced"}
    return tables


def _random(seed: int, S: int, n: int, lam: float, theorem: str, **kw: Any) -> Scenario:
    return from_dict(_tables(seed, S, n, lam, theorem, **kw))


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), S=st.integers(1, 3), n=st.integers(3, 7),
       lam=st.floats(0.02, 0.9))
@_MANY
def test_announced_populations_meet_every_constraint_of_problem2(theorem, seed, S, n, lam) -> None:
    """Random sub-populations: binding state boxes, finite deep boxes, mu_s != 1, signed factors
    (theorem3). No QP is infeasible, no slack, and Problem 2 holds on every agent, the deep
    state and the deep action at every step."""
    sc = _random(seed, S, n, lam, theorem)
    res = simulate_populations(sc)
    assert res.max_slack <= 1e-7
    assert res.max_violation <= 1e-9


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), S=st.integers(2, 3), lam=st.floats(0.02, 0.9))
@_SOME
def test_announced_population_actions_hold_for_any_dynamics(theorem, seed, S, lam) -> None:
    """Without state boxes every local action box contains 0 (Lemma 2'): no QP is infeasible
    even for unstable A_s, and the action constraints hold exactly."""
    tables = _tables(seed, S, 6, lam, theorem, stable=False)
    for key in ("x_min", "x_max", "xbar_min", "xbar_max"):
        tables["constraints"].pop(key)
    res = simulate_populations(from_dict(tables))
    assert res.max_slack == 0.0
    assert res.max_violation <= 1e-15


def test_state_and_deep_bounds_bind_in_the_random_population_scenarios() -> None:
    """The properties above are about constrained runs: agent boxes are reached."""
    touched = 0
    for seed in range(10):
        sc = _random(seed, 2, 6, 0.1, "theorem2")
        res = simulate_populations(sc)
        c = sc.constraints
        gap = min(np.minimum(c.x_max - res.x, res.x - c.x_min).min(),
                  np.minimum(c.u_max - res.u[:-1], res.u[:-1] - c.u_min).min())
        touched += gap <= 1e-6
    assert touched >= 5


def test_deep_shares_are_public_positive_and_sum_to_one() -> None:
    sc = _random(3, 3, 7, 0.1, "theorem3")
    model = parse_populations(sc)
    w = deep_shares(population_public(model, model.alpha, model.gamma, sc.r))
    assert (w[model.active] > 0).all() and w.sum() == pytest.approx(1.0, abs=1e-15)
    boxes = population_boxes(sc, model)
    check_announced(sc, model, boxes)  # Lemma 1' on the team's own factors
    c = sc.constraints
    for s, p in enumerate(model.pops):  # the own boxes: agent box n kappa_i w_s D
        lo, hi = boxes.own_x[s].of(model.kappa[p.members])
        assert (hi <= c.x_max + 1e-15).all() and (lo >= c.x_min - 1e-15).all()


def test_a_population_without_deep_state_keeps_its_agent_box() -> None:
    """alpha = 0 in one population: no deep state, its agents' own box is [lo, hi]."""
    tables = _tables(21, 2, 6, 0.1, "theorem2")
    tables["populations"][0]["alpha"] = 0.0
    sc = from_dict(tables)
    model = parse_populations(sc)
    assert model.active.tolist() == [1]
    boxes = population_boxes(sc, model)
    lo, hi = boxes.own_u[0].of(0.0)
    assert np.array_equal(hi, sc.constraints.u_max) and np.array_equal(lo, sc.constraints.u_min)
    res = simulate_populations(sc)
    assert res.max_slack <= 1e-7 and res.max_violation <= 1e-9


def test_leader_follower_constrained_announced_beats_the_paper_split() -> None:
    new = simulate_populations(load("leader-follower-constrained"))
    paper = simulate_populations(load("leader-follower-constrained",
                                      overrides={"rhc.bounds": "theorem2", "rhc.lambda": 0.5}))
    assert load("leader-follower-constrained").rhc.bounds == "announced"
    assert new.max_violation == 0.0 and new.max_slack <= 1e-7
    assert new.cost < 0.7 * paper.cost  # 83.91 against 128.05


def test_refusals_say_why() -> None:
    tables = _tables(1, 2, 5, 0.1, "theorem2")
    tables["constraints"]["u_min"] = [0.01] * len(tables["constraints"]["u_min"])
    with pytest.raises(ConfigError, match="contain the origin"):
        simulate_populations(from_dict(tables))
