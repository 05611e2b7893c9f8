"""Tests for deepteams.consensus.weights: designs, the doubly-stochastic check, FDLA."""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.common.errors import GraphError
from deepteams.common.model import graphs
from deepteams.consensus import weights
from deepteams.consensus.analysis import slem


def _graphs() -> dict[str, np.ndarray]:
    x = np.random.default_rng(1).random((30, 2))
    return {
        "single": graphs.complete(1),
        "pair": graphs.complete(2),
        "complete6": graphs.complete(6),
        "ring9": graphs.ring(9),
        "ring10": graphs.ring(10),
        "path8": graphs.path(8),
        "star7": graphs.star(7),
        "grid12": graphs.grid(12),
        "geometric30": graphs.random_geometric(x, 0.35),
        "knn30": graphs.k_nearest(x, 3),
        "er25": graphs.erdos_renyi(25, 0.2, seed=3),
    }


GRAPHS = _graphs()

# Optimal SLEMs of the FDLA semidefinite program (Xiao & Boyd 2004), computed once with
# CVXPY + Clarabel (sigma_max(W - 11ᵀ/n) over the edge weights) for the graphs above.
FDLA_OPTIMUM = {
    "path8": 0.92387954,
    "star7": 0.75,
    "ring10": 0.82566455,
    "grid12": 0.77843819,
    "geometric30": 0.80337214,
    "er25": 0.71102587,
}


@pytest.fixture(scope="module")
def fastest_weights() -> dict[str, np.ndarray]:
    return {name: weights.fastest(adj) for name, adj in GRAPHS.items()}


def assert_consensus_matrix(W: np.ndarray, adj: np.ndarray) -> None:
    n = adj.shape[0]
    np.testing.assert_allclose(W.sum(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(W, W.T)
    assert np.all(W[~adj & ~np.eye(n, dtype=bool)] == 0.0)
    assert slem(W) < 1.0 - 1e-9 or n == 1


@pytest.mark.parametrize("name", ["metropolis", "max-degree", "best-constant"])
@pytest.mark.parametrize("graph", sorted(GRAPHS))
def test_designs_are_consensus_matrices(name: str, graph: str) -> None:
    adj = GRAPHS[graph]
    W = weights.design(name, adj)
    assert_consensus_matrix(W, adj)
    np.testing.assert_array_equal(weights.check_doubly_stochastic(W, adj), W)  # W, unchanged


@pytest.mark.parametrize("graph", sorted(GRAPHS))
def test_fastest_is_consensus_matrix(graph: str, fastest_weights: dict[str, np.ndarray]) -> None:
    assert_consensus_matrix(fastest_weights[graph], GRAPHS[graph])


@pytest.mark.parametrize("graph", sorted(GRAPHS))
def test_fastest_never_worse(graph: str, fastest_weights: dict[str, np.ndarray]) -> None:
    adj = GRAPHS[graph]
    s = slem(fastest_weights[graph])
    assert s <= slem(weights.best_constant(adj)) + 1e-12
    assert s <= slem(weights.metropolis(adj)) + 1e-12
    assert s <= slem(weights.max_degree(adj)) + 1e-12


@pytest.mark.parametrize("graph", sorted(FDLA_OPTIMUM))
def test_fastest_reaches_sdp_optimum(graph: str, fastest_weights: dict[str, np.ndarray]) -> None:
    assert slem(fastest_weights[graph]) == pytest.approx(FDLA_OPTIMUM[graph], abs=2e-7)


def test_fastest_strictly_better_on_irregular_graphs(
    fastest_weights: dict[str, np.ndarray],
) -> None:
    for graph in ("grid12", "geometric30", "knn30", "er25"):
        better = min(
            slem(weights.best_constant(GRAPHS[graph])), slem(weights.metropolis(GRAPHS[graph]))
        )
        assert slem(fastest_weights[graph]) < better - 1e-3, graph


@pytest.mark.parametrize("graph", ["ring10", "star7", "complete6"])
def test_fastest_is_best_constant_on_edge_transitive(
    graph: str, fastest_weights: dict[str, np.ndarray]
) -> None:
    # symmetry + convexity: a constant edge weight is optimal, so best-constant is the optimum
    assert slem(fastest_weights[graph]) == pytest.approx(
        slem(weights.best_constant(GRAPHS[graph])), abs=1e-7
    )


def test_fastest_may_use_negative_weights() -> None:
    # Xiao & Boyd: optimal weights need not be nonnegative; the design must allow them
    W = weights.fastest(graphs.random_geometric(np.random.default_rng(1).random((30, 2)), 0.35))
    assert W.min() < 0.0


def test_metropolis_formula() -> None:
    adj = graphs.star(4)  # center degree 3, leaves degree 1
    W = weights.metropolis(adj)
    np.testing.assert_allclose(W[0, 1:], 0.25)
    np.testing.assert_allclose(np.diag(W), [0.25, 0.75, 0.75, 0.75])


def test_max_degree_formula() -> None:
    adj = graphs.grid(9)
    np.testing.assert_allclose(weights.max_degree(adj), np.eye(9) - graphs.laplacian(adj) / 5.0)


def test_max_degree_converges_on_bipartite_ring() -> None:
    assert slem(weights.max_degree(graphs.ring(10))) < 1.0 - 1e-6


def test_best_constant_slem() -> None:
    for graph in ("path8", "grid12", "er25"):
        lam = np.linalg.eigvalsh(graphs.laplacian(GRAPHS[graph]))
        expected = (lam[-1] - lam[1]) / (lam[-1] + lam[1])
        assert slem(weights.best_constant(GRAPHS[graph])) == pytest.approx(expected, abs=1e-12)


def test_complete_graph_weights_average_in_one_round() -> None:
    n = 6
    for name in ("metropolis", "max-degree", "best-constant", "fastest"):
        np.testing.assert_allclose(weights.design(name, graphs.complete(n)), np.full((n, n), 1 / n))


def test_edge_weight_round_trip() -> None:
    adj = GRAPHS["er25"]
    w = np.random.default_rng(0).normal(size=adj.sum() // 2)
    W = weights.from_edge_weights(adj, w)
    np.testing.assert_array_equal(weights.edge_weights(W, adj), w)
    weights.check_doubly_stochastic(W, adj)
    with pytest.raises(GraphError, match="one weight per edge"):
        weights.from_edge_weights(adj, w[:-1])


def test_design_dispatch() -> None:
    adj = GRAPHS["grid12"]
    assert set(weights.WEIGHTS) == {"metropolis", "max-degree", "best-constant", "fastest"}
    np.testing.assert_array_equal(weights.design("metropolis", adj), weights.metropolis(adj))
    np.testing.assert_array_equal(weights.design("best-constant", adj), weights.best_constant(adj))
    with pytest.raises(GraphError, match="unknown weight design 'uniform'; choose one of"):
        weights.design("uniform", adj)


@pytest.mark.parametrize("name", weights.WEIGHTS)
def test_designs_reject_disconnected(name: str) -> None:
    adj = np.zeros((4, 4), dtype=bool)
    adj[0, 1] = adj[1, 0] = adj[2, 3] = adj[3, 2] = True
    with pytest.raises(GraphError, match="disconnected: 2 components"):
        weights.design(name, adj)


# --------------------------------------------------------------------------- the check


def test_check_rejects_bad_row_sum() -> None:
    adj = graphs.path(3)
    W = weights.metropolis(adj)
    W[1, 1] += 1e-9
    with pytest.raises(GraphError, match="row 1 sums to"):
        weights.check_doubly_stochastic(W, adj)
    weights.check_doubly_stochastic(W, adj, tol=1e-8)


def test_check_rejects_weight_off_the_graph() -> None:
    adj = graphs.path(3)
    W = np.full((3, 3), 1 / 3)
    with pytest.raises(GraphError, match=r"W\[0, 2\] = 0.333 but agents 0 and 2 are not linked"):
        weights.check_doubly_stochastic(W, adj)


def test_check_symmetry_only_where_required() -> None:
    adj = graphs.ring(5)
    shift = np.roll(np.eye(5), 1, axis=1)  # doubly stochastic, one-way along the ring
    W = 0.5 * np.eye(5) + 0.5 * shift
    with pytest.raises(GraphError, match="not symmetric"):
        weights.check_doubly_stochastic(W, adj)
    np.testing.assert_array_equal(weights.check_doubly_stochastic(W, adj, symmetric=False), W)


def test_check_rejects_wrong_shape_and_nan() -> None:
    adj = graphs.path(3)
    with pytest.raises(GraphError, match=r"shape \(2, 2\), the graph needs \(3, 3\)"):
        weights.check_doubly_stochastic(np.eye(2), adj)
    W = weights.metropolis(adj)
    W[0, 0] = np.nan
    with pytest.raises(GraphError, match="NaN"):
        weights.check_doubly_stochastic(W, adj)
