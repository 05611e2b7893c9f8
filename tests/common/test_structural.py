"""Soft structural constraints (Section 4B.2) against the joint LQ of the same problem."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from deepteams.common.errors import ConfigError
from deepteams.common.model.features import (
    Decomposition,
    JointTeamLQ,
    batch_optimum,
    cost_gap,
    problem_from_scenario,
    rollout,
    simulate_team,
    true_cost,
)
from deepteams.common.model.generate import random_tables
from deepteams.common.model.scenario import from_dict, load
from deepteams.common.model.structural import simulate_structural, structural_terms, terms_for_gap


def _scenario(seed: int, *, n: int = 6, T: int = 8, d_x: int = 2, d_u: int = 2, **structural: Any):
    rng = np.random.default_rng(seed)
    tables = random_tables(rng, n=n, T=T, d_x=d_x, d_u=d_u)
    tables["structural"] = structural or {
        "actions": {"graph": "ring", "operator": "laplacian", "gain": -0.3, "weight": 2.0,
                    "H0": (0.1 * rng.standard_normal((d_u, d_x))).tolist()},
        "dynamics": {"graph": [[0, 1], [1, 2, 2.0], [3, 0], [2, 3]], "directed": True,
                     "operator": "adjacency", "gain": 0.4, "weight": 1.5},
    }
    return from_dict(tables)


@pytest.mark.parametrize("seed", range(5))
def test_full_rank_decomposition_is_the_joint_optimum(seed: int) -> None:
    sc = _scenario(seed)
    assert np.ptp(sc.gamma) > 0.1
    dec, cen = simulate_structural(sc), simulate_structural(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    np.testing.assert_allclose(dec.u, cen.u, atol=1e-9)


def test_joint_oracle_is_the_batch_least_squares_optimum() -> None:
    sc = _scenario(11, n=4, T=6)
    prob = problem_from_scenario(sc, structural_terms(sc))
    x, u = batch_optimum(prob)
    assert simulate_team(prob, "centralized").cost == pytest.approx(true_cost(prob, x, u), rel=1e-9)


def test_feature_form_at_full_rank_is_the_joint_form() -> None:
    sc = _scenario(2)
    prob = problem_from_scenario(sc, structural_terms(sc))
    JQ, JR, JN = prob.feature_joint()
    for got, want in ((JQ, prob.stage("JQ")), (JR, prob.stage("JR")), (JN, prob.stage("JN"))):
        np.testing.assert_allclose(got, want, atol=1e-10)


@pytest.mark.parametrize("dims", [(3, 1), (1, 2)])
def test_other_dimensions_with_a_coupling_matrix(dims: tuple[int, int]) -> None:
    d_x, d_u = dims
    rng = np.random.default_rng(1)
    sc = _scenario(3, d_x=d_x, d_u=d_u, actions={
        "graph": "path", "gain": 0.5, "weight": 3.0, "K": rng.standard_normal((d_u, d_x)).tolist()})
    dec, cen = simulate_structural(sc), simulate_structural(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)


@pytest.mark.parametrize("seed", range(2))
def test_every_truncation_is_solved_exactly_and_the_gap_closes(seed: int) -> None:
    sc = _scenario(20 + seed)
    opt = simulate_structural(sc, "centralized").cost
    gaps = []
    for k in range(sc.n + 1):
        prob = problem_from_scenario(sc, structural_terms(sc, k))
        x, u = rollout(prob, Decomposition(prob))
        _, um = rollout(prob, JointTeamLQ(prob, model=True))
        np.testing.assert_allclose(u, um, atol=1e-9)  # the decomposition solves the truncated problem
        gaps.append((true_cost(prob, x, u) - opt) / opt)
    assert min(gaps) >= -1e-12 and gaps[0] > 1e-4
    assert abs(gaps[-1]) <= 1e-9


def test_a_heavy_soft_constraint_becomes_the_hard_one() -> None:
    tables = random_tables(np.random.default_rng(4), n=6, T=8)
    tables["dynamics"] = {"A": np.eye(2).tolist(), "B": np.eye(2).tolist()}
    tables["structural"] = {"actions": {"graph": "ring", "gain": -0.2, "weight": 1e6}}
    sc = from_dict(tables)
    res = simulate_structural(sc)
    from deepteams.common.model.features import graph_adjacency
    from deepteams.common.model.structural import graph_operator

    H = -0.2 * np.kron(graph_operator(graph_adjacency("ring", sc.n, "g"), "laplacian"), np.eye(2))
    resid = [np.abs(res.u[k].reshape(-1) - H @ res.x[k].reshape(-1)).max() for k in range(sc.T - 1)]
    assert max(resid) < 1e-4  # u = H x (the consensus protocol) up to O(1 / weight)


def test_structural_builtin() -> None:
    sc = load("structural")
    dec, cen = simulate_structural(sc), simulate_structural(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    opt, rows = cost_gap(sc, [0, 3, sc.n - 1], terms_for_gap)
    gaps = [g for _, _, g in rows]
    assert gaps[0] > gaps[1] > 0 and abs(gaps[2]) <= 1e-9  # rank L = n - 1 on a ring


@pytest.mark.parametrize(("table", "field"), [
    ({"actions": {"operator": "incidence"}}, "structural.actions.operator"),
    ({"actions": {"graph": "lattice"}}, "structural.actions.graph"),
    ({"dynamics": {"weight": -2.0}}, "structural.dynamics.weight"),
    ({"dynamics": {"S0": [[1.0, 0.0]]}}, "structural.dynamics.S0"),
    ({"actions": {"directed": "yes"}}, "structural.actions.directed"),
    ({"k": 1.5, "actions": {}}, "structural.k"),
    ({"forces": {}}, "structural.forces"),
    ({}, "structural"),
])
def test_invalid_tables_name_the_field(table: dict, field: str) -> None:
    tables = random_tables(np.random.default_rng(0), n=4, T=5)
    tables["structural"] = table
    with pytest.raises(ConfigError) as exc:
        simulate_structural(from_dict(tables))
    assert exc.value.field == field


def test_coupling_matrix_is_required_when_dimensions_differ() -> None:
    tables = random_tables(np.random.default_rng(0), n=4, T=5, d_x=2, d_u=1)
    tables["structural"] = {"actions": {"graph": "ring"}}
    with pytest.raises(ConfigError) as exc:
        simulate_structural(from_dict(tables))
    assert exc.value.field == "structural.actions.K"
