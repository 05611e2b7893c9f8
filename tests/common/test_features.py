"""Multiple features (Section 4B): the gamma-orthogonal decomposition against the joint LQ."""

from __future__ import annotations

import doctest
from typing import Any

import numpy as np
import pytest

from deepteams.common.control.riccati import riccati
from deepteams.common.errors import ConfigError
from deepteams.common.model import features
from deepteams.common.model.cost import team_cost
from deepteams.common.model.features import (
    Decomposition,
    JointTeamLQ,
    batch_optimum,
    cost_gap,
    feature_terms,
    graph_adjacency,
    laplacian,
    problem_from_scenario,
    riccati_cross,
    rollout,
    simulate_features,
    simulate_team,
    true_cost,
)
from deepteams.common.model.generate import random_tables
from deepteams.common.model.scenario import from_dict, load
from deepteams.common.simulate import simulate


def _sets(rng: np.random.Generator, n: int, T: int, d: int, f: int) -> list[dict[str, Any]]:
    out = []
    for j in range(f):
        M = rng.standard_normal((d, d))
        out.append({"name": f"f{j}", "alpha": rng.uniform(-1, 1, n).tolist(),
                    "Qbar": (M @ M.T / d).tolist(), "Rbar": (0.2 * np.eye(d)).tolist(),
                    "s": rng.uniform(-2, 2, (T, d)).tolist()})
    return out


def test_doctests() -> None:
    assert doctest.testmod(features, raise_on_error=True).failed == 0


def test_riccati_cross_without_cross_terms_is_the_riccati_recursion() -> None:
    rng = np.random.default_rng(0)
    A, B = np.eye(3) + 0.2 * rng.standard_normal((3, 3)), rng.standard_normal((3, 2))
    M = rng.standard_normal((3, 3))
    Q, R = M @ M.T, np.diag([1.0, 2.0])
    T = 9
    a = riccati(A, B, Q, R, T)
    b = riccati_cross(A, B, np.tile(Q, (T, 1, 1)), np.tile(R, (T - 1, 1, 1)), np.zeros((T - 1, 3, 2)))
    np.testing.assert_allclose(b.P, a.P, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.theta, a.theta, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_base_term_reproduces_the_single_feature_solver(seed: int) -> None:
    tables = random_tables(np.random.default_rng(seed), n=5, T=9)
    sc = from_dict(tables)
    prob = problem_from_scenario(sc)
    dec, ref = simulate_team(prob), simulate(sc, "centralized")
    assert dec.cost == pytest.approx(ref.cost, rel=1e-9)
    assert true_cost(prob, dec.x, dec.u) == pytest.approx(team_cost(sc, dec.x, dec.u), rel=1e-12)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("f", [1, 2, 3])
def test_extra_feature_sets_decompose_exactly(seed: int, f: int) -> None:
    rng = np.random.default_rng(10 * f + seed)
    tables = random_tables(rng, n=7, T=9)
    tables["features"] = {"sets": _sets(rng, 7, 9, 2, f)}
    sc = from_dict(tables)
    assert np.ptp(sc.gamma) > 0.1  # heterogeneous: the features are not gamma-orthogonal
    dec, cen = simulate_features(sc), simulate_features(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    np.testing.assert_allclose(dec.u, cen.u, atol=1e-9)
    assert sum(dec.extra["global_sizes"]) == (f + 1) * sc.d_x  # size f + 1 features, not n


def test_joint_oracle_is_the_batch_least_squares_optimum() -> None:
    rng = np.random.default_rng(42)
    tables = random_tables(rng, n=4, T=6)
    tables["features"] = {"sets": _sets(rng, 4, 6, 2, 2), "cohesive": {"graph": "path", "weight": 0.7}}
    prob = problem_from_scenario(from_dict(tables), feature_terms(from_dict(tables)))
    x, u = batch_optimum(prob)
    assert simulate_team(prob, "centralized").cost == pytest.approx(true_cost(prob, x, u), rel=1e-9)


def test_dependent_and_zero_features_are_orthogonalized_away() -> None:
    rng = np.random.default_rng(3)
    tables = random_tables(rng, n=6, T=8)
    alpha = tables["agents"]["alpha"]
    sets = _sets(rng, 6, 8, 2, 2)
    sets[0]["alpha"] = (2.0 * np.array(alpha)).tolist()  # parallel to the deep state's factors
    sets[1]["alpha"] = [0.0] * 6  # no deep state at all
    tables["features"] = {"sets": sets}
    sc = from_dict(tables)
    dec, cen = simulate_features(sc), simulate_features(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    assert dec.extra["global_sizes"] == [sc.d_x]  # one independent direction is left


def test_orthogonal_features_give_f_plus_one_global_problems() -> None:
    n, T = 8, 10
    rng = np.random.default_rng(5)
    tables = random_tables(rng, n=n, T=T)
    tables["agents"].update(alpha=1.0, gamma=1.0)
    H = np.array([[1, 1, 1, 1], [1, -1, 1, -1], [1, 1, -1, -1], [1, -1, -1, 1]], float)
    sets = _sets(rng, n, T, 2, 3)
    for j, row in enumerate(H[1:]):
        sets[j]["alpha"] = np.repeat(row, 2).tolist()  # Walsh patterns: orthogonal to 1 and each other
    tables["features"] = {"sets": sets}
    sc = from_dict(tables)
    dec, cen = simulate_features(sc), simulate_features(sc, "centralized")
    assert dec.extra["global_sizes"] == [sc.d_x] * 4
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)


@pytest.mark.parametrize("graph", ["ring", "path", "complete", "star", [[0, 1, 2.0], [1, 3], [2, 4, 0.5]]])
def test_cohesive_truncation_is_exact_for_its_model_and_reaches_the_optimum(graph: Any) -> None:
    rng = np.random.default_rng(7)
    n = 6
    tables = random_tables(rng, n=n, T=8)
    tables["features"] = {"cohesive": {"graph": graph, "weight": 1.5, "W": [2.0, 0.5]}}
    sc = from_dict(tables)
    rank = int(np.linalg.matrix_rank(laplacian(graph_adjacency(graph, n, "g"))))
    opt = simulate_features(sc, "centralized").cost
    gaps = []
    for k in range(rank + 1):
        prob = problem_from_scenario(sc, feature_terms(sc, k))
        x, u = rollout(prob, Decomposition(prob))
        xm, um = rollout(prob, JointTeamLQ(prob, model=True))  # the oracle of the truncated problem
        np.testing.assert_allclose(u, um, atol=1e-9)
        gaps.append((true_cost(prob, x, u) - opt) / opt)
    assert min(gaps) >= -1e-12  # the optimum is the optimum...
    assert gaps[0] > 1e-4  # ...ignoring cohesion costs something...
    assert abs(gaps[-1]) <= 1e-9  # ...and at full rank the truncated controller is the optimum


def test_cohesive_builtin() -> None:
    sc = load("cohesive")
    res = simulate_features(sc)  # k = 4 dominant features
    assert res.extra["global_sizes"] == [sc.d_x] * 5  # alpha = gamma = 1: 1 + k orthogonal problems
    opt, rows = cost_gap(sc, [0, 4, sc.n - 1, sc.n])
    gap = {k: g for k, _, g in rows}
    assert rows[1][1] == pytest.approx(res.cost, rel=1e-12)
    assert gap[0] > gap[4] > 0.0
    assert abs(gap[sc.n - 1]) <= 1e-9 and abs(gap[sc.n]) <= 1e-9  # rank L = n - 1 on a ring
    assert simulate_features(sc, "centralized").cost == pytest.approx(opt, rel=1e-12)


def _tables(**features_table: Any) -> dict[str, Any]:
    tables = random_tables(np.random.default_rng(0), n=4, T=5)
    tables["features"] = features_table
    return tables


@pytest.mark.parametrize(("table", "field"), [
    ({"k": -1, "cohesive": {"graph": "ring"}}, "features.k"),
    ({"cohesive": {"graph": "torus"}}, "features.cohesive.graph"),
    ({"cohesive": {"graph": [[0, 9]]}}, "features.cohesive.graph[0]"),
    ({"cohesive": {"graph": "ring", "weight": -1.0}}, "features.cohesive.weight"),
    ({"cohesive": {"graph": "ring", "W": [[1.0, 0.0], [0.0, -1.0]]}}, "features.cohesive.W"),
    ({"cohesive": {"weight": 1.0}}, "features.cohesive.graph"),
    ({"sets": [{"alpha": [1.0, 2.0]}]}, "features.sets[0].alpha"),
    ({"sets": [{"alpha": 1.0, "Qbar": [[1.0]]}]}, "features.sets[0].Qbar"),
    ({"colour": 1}, "features.colour"),
])
def test_invalid_tables_name_the_field(table: dict, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        simulate_features(from_dict(_tables(**table)))
    assert exc.value.field == field


def test_a_nonconvex_feature_cost_is_refused() -> None:
    tables = _tables(sets=[{"alpha": 1.0, "Qbar": [[-50.0, 0.0], [0.0, -50.0]]}])
    with pytest.raises(ConfigError, match="must be positive semi-definite"):
        simulate_features(from_dict(tables))


def test_constraints_are_refused() -> None:
    tables = random_tables(np.random.default_rng(0), n=4, T=5, constrained="theorem2")
    tables["features"] = {"cohesive": {"graph": "ring"}}
    with pytest.raises(ConfigError) as exc:
        simulate_features(from_dict(tables))
    assert exc.value.field == "constraints"
