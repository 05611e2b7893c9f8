"""Tests for deepteams.common.model.graphs: builders, connectivity, edge lists, queries."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist

from deepteams.common.errors import DimensionError, GraphError
from deepteams.common.model import graphs

RNG_POSITIONS = np.random.default_rng(7).random((40, 2))


def assert_valid(adj: np.ndarray) -> None:
    """Boolean, square, symmetric, no self loops, connected."""
    assert adj.dtype == bool
    assert adj.ndim == 2 and adj.shape[0] == adj.shape[1]
    assert np.array_equal(adj, adj.T)
    assert not np.any(np.diag(adj))
    assert connected_components(adj, directed=False)[0] == 1


# --------------------------------------------------------------------------- builders


@pytest.mark.parametrize("n", [1, 2, 5, 9])
def test_complete(n: int) -> None:
    adj = graphs.complete(n)
    assert_valid(adj)
    assert np.all(graphs.degrees(adj) == n - 1)


@pytest.mark.parametrize("n", [3, 4, 10])
def test_ring(n: int) -> None:
    adj = graphs.ring(n)
    assert_valid(adj)
    assert np.all(graphs.degrees(adj) == 2)
    assert graphs.neighbors(adj, 0) == [1, n - 1]


def test_small_rings() -> None:
    assert graphs.degrees(graphs.ring(1)).tolist() == [0]
    assert graphs.degrees(graphs.ring(2)).tolist() == [1, 1]


@pytest.mark.parametrize("n", [1, 2, 6])
def test_path(n: int) -> None:
    adj = graphs.path(n)
    assert_valid(adj)
    assert adj.sum() // 2 == n - 1
    if n >= 2:
        assert graphs.degrees(adj).tolist() == [1] + [2] * (n - 2) + [1]


@pytest.mark.parametrize("center", [0, 3])
def test_star(center: int) -> None:
    adj = graphs.star(6, center=center)
    assert_valid(adj)
    d = graphs.degrees(adj)
    assert d[center] == 5
    assert np.all(np.delete(d, center) == 1)
    assert graphs.neighbors(adj, center) == [j for j in range(6) if j != center]


def test_star_rejects_bad_center() -> None:
    with pytest.raises(GraphError, match="center"):
        graphs.star(4, center=4)


@pytest.mark.parametrize(
    ("n", "cols", "rows_cols"),
    [(12, None, (3, 4)), (16, None, (4, 4)), (12, 6, (2, 6)), (7, None, (1, 7)), (1, None, (1, 1))],
)
def test_grid(n: int, cols: int | None, rows_cols: tuple[int, int]) -> None:
    adj = graphs.grid(n, cols)
    assert_valid(adj)
    r, c = rows_cols
    assert adj.sum() // 2 == r * (c - 1) + c * (r - 1)
    if r >= 2 and c >= 2:
        assert graphs.degrees(adj)[0] == 2  # a corner
        assert graphs.degrees(adj).max() == (4 if r >= 3 and c >= 3 else 3)
    # node r * cols + c is linked to its right and lower neighbours
    if c >= 2:
        assert adj[0, 1]
    if r >= 2:
        assert adj[0, c]


def test_grid_rejects_non_factoring() -> None:
    with pytest.raises(GraphError, match="do not fill rows of 5 columns"):
        graphs.grid(12, cols=5)
    with pytest.raises(GraphError, match="cols"):
        graphs.grid(12, cols=0)


def test_random_geometric_matches_definition() -> None:
    adj = graphs.random_geometric(RNG_POSITIONS, 0.3)
    assert_valid(adj)
    expected = cdist(RNG_POSITIONS, RNG_POSITIONS) <= 0.3
    np.fill_diagonal(expected, False)
    assert np.array_equal(adj, expected)


def test_random_geometric_tiny_radius_is_disconnected() -> None:
    with pytest.raises(GraphError, match=r"disconnected: \d+ components.*increase the radius"):
        graphs.random_geometric(RNG_POSITIONS, 1e-3)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("nan")])
def test_random_geometric_rejects_bad_radius(radius: float) -> None:
    with pytest.raises(GraphError, match="radius"):
        graphs.random_geometric(RNG_POSITIONS, radius)


def test_positions_must_be_two_dimensional() -> None:
    with pytest.raises(DimensionError, match=r"positions: expected shape \(n, d\)"):
        graphs.random_geometric(np.zeros(5), 1.0)


@pytest.mark.parametrize("k", [3, 4, 6])
def test_k_nearest_is_symmetrized_knn(k: int) -> None:
    adj = graphs.k_nearest(RNG_POSITIONS, k)
    assert_valid(adj)
    d = cdist(RNG_POSITIONS, RNG_POSITIONS)
    np.fill_diagonal(d, np.inf)
    directed = np.zeros_like(adj)
    for i, row in enumerate(np.argsort(d, axis=1)[:, :k]):
        directed[i, row] = True
    assert np.array_equal(adj, directed | directed.T)
    assert np.all(graphs.degrees(adj) >= k)


def test_k_nearest_rejects_bad_k() -> None:
    for k in (0, 40):
        with pytest.raises(GraphError, match=r"k must be an integer in \[1, n-1\]"):
            graphs.k_nearest(RNG_POSITIONS, k)


def test_k_nearest_two_clusters_is_disconnected() -> None:
    x = np.vstack([np.zeros((4, 2)) + np.arange(4)[:, None] * 0.01, np.full((4, 2), 10.0)])
    x[4:, 0] += np.arange(4) * 0.01
    with pytest.raises(GraphError, match="disconnected: 2 components"):
        graphs.k_nearest(x, 2)


def test_erdos_renyi_is_seeded() -> None:
    a = graphs.erdos_renyi(30, 0.3, seed=4)
    assert_valid(a)
    assert np.array_equal(a, graphs.erdos_renyi(30, 0.3, seed=4))
    assert not np.array_equal(a, graphs.erdos_renyi(30, 0.3, seed=5))
    assert np.array_equal(graphs.erdos_renyi(6, 1.0, seed=0), graphs.complete(6))


def test_erdos_renyi_p_zero_is_disconnected() -> None:
    with pytest.raises(GraphError, match="disconnected: 5 components"):
        graphs.erdos_renyi(5, 0.0, seed=0)


def test_erdos_renyi_rejects_bad_p() -> None:
    with pytest.raises(GraphError, match=r"p must be in \[0, 1\]"):
        graphs.erdos_renyi(5, 1.5)


@pytest.mark.parametrize("n", [0, -1, 2.5, True])
def test_builders_reject_bad_n(n: object) -> None:
    with pytest.raises(GraphError, match="integer >= 1"):
        graphs.complete(n)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- edge lists

EDGE_TEXT = """# a 4-cycle with a chord
0 1
1 2   # inline comment

2 3
3 0
0 2
"""


def test_from_edge_list_text() -> None:
    adj = graphs.from_edge_list(EDGE_TEXT, 4)
    assert_valid(adj)
    assert graphs.degrees(adj).tolist() == [3, 2, 3, 2]


def test_from_edge_list_file(tmp_path: Path) -> None:
    f = tmp_path / "edges.txt"
    f.write_text(EDGE_TEXT)
    expected = graphs.from_edge_list(EDGE_TEXT, 4)
    assert np.array_equal(graphs.from_edge_list(f, 4), expected)
    assert np.array_equal(graphs.from_edge_list(str(f), 4), expected)


def test_from_edge_list_pairs() -> None:
    assert np.array_equal(graphs.from_edge_list([(0, 1), (1, 2)], 3), graphs.path(3))
    with pytest.raises(GraphError, match="edge 1"):
        graphs.from_edge_list([(0, 1), (1, 2.5)], 3)


def test_from_edge_list_missing_file(tmp_path: Path) -> None:
    for missing in (tmp_path / "missing.txt", str(tmp_path / "missing.txt")):
        with pytest.raises(GraphError, match="cannot read edge list .*missing.txt"):
            graphs.from_edge_list(missing, 3)
    assert np.array_equal(graphs.from_edge_list("0 1", 2), graphs.complete(2))  # one-line text


def test_from_edge_list_isolated_node() -> None:
    with pytest.raises(GraphError, match="disconnected: 2 components; the average is unreachable"):
        graphs.from_edge_list("0 1\n1 2\n", 4)


@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("0 1\n# ok\n1 x\n", "line 3", "expected two integer node indices"),
        ("0 1\n1 2 3\n", "line 2", "expected two integer node indices"),
        ("0 1\n1\n", "line 2", "expected two integer node indices"),
        ("0 1\n1 7\n", "line 2", "node index out of range"),
        ("0 -1\n", "line 1", "node index out of range"),
        ("0 1\n2 2\n", "line 2", "self loop"),
    ],
)
def test_from_edge_list_bad_lines(text: str, where: str, what: str) -> None:
    with pytest.raises(GraphError, match=f"edge list {where}: {what}"):
        graphs.from_edge_list(text, 3)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 12))
def test_edge_list_round_trip(seed: int, n: int) -> None:
    upper = np.triu(np.random.default_rng(seed).random((n, n)) < 0.4, 1)
    adj = upper | upper.T | graphs.path(n)  # the path keeps it connected
    text = "\n".join(f"{i} {j}" for i, j in zip(*np.nonzero(np.triu(adj, 1)), strict=True))
    assert np.array_equal(graphs.from_edge_list(text + "\n", n), adj)


# --------------------------------------------------------------------------- build


def test_build_dispatches_every_topology(tmp_path: Path) -> None:
    x = RNG_POSITIONS
    n = x.shape[0]
    kwargs = {
        "geometric": {"radius": 0.3},
        "knn": {"k": 4},
        "erdos-renyi": {"p": 0.3, "seed": 1},
        "edges": {"edges": "\n".join(f"{i} {i + 1}" for i in range(n - 1))},
    }
    expected = {
        "complete": graphs.complete(n),
        "ring": graphs.ring(n),
        "path": graphs.path(n),
        "star": graphs.star(n),
        "grid": graphs.grid(n),
        "geometric": graphs.random_geometric(x, 0.3),
        "knn": graphs.k_nearest(x, 4),
        "erdos-renyi": graphs.erdos_renyi(n, 0.3, seed=1),
        "edges": graphs.path(n),
    }
    assert set(expected) == set(graphs.TOPOLOGIES)
    for name in graphs.TOPOLOGIES:
        adj = graphs.build(name, n, x, **kwargs.get(name, {}))
        assert_valid(adj)
        assert np.array_equal(adj, expected[name]), name


def test_build_unknown_name_lists_choices() -> None:
    with pytest.raises(GraphError, match="unknown topology 'torus'; choose one of complete, ring"):
        graphs.build("torus", 4)


@pytest.mark.parametrize(
    ("name", "kwargs", "missing"),
    [
        ("geometric", {"radius": 0.3}, "positions"),
        ("geometric", {"positions": RNG_POSITIONS}, "radius"),
        ("knn", {"positions": RNG_POSITIONS}, "k"),
        ("erdos-renyi", {}, "p"),
        ("edges", {}, "edges"),
    ],
)
def test_build_missing_parameter(name: str, kwargs: dict, missing: str) -> None:
    with pytest.raises(GraphError, match=f"topology '{name}' needs {missing}="):
        graphs.build(name, 40, **kwargs)


def test_build_positions_must_match_n() -> None:
    with pytest.raises(DimensionError, match=r"expected shape \(10, d\), found \(40, 2\)"):
        graphs.build("geometric", 10, RNG_POSITIONS, radius=0.3)


# --------------------------------------------------------------------------- checks, queries


def test_require_connected_message() -> None:
    adj = np.zeros((3, 3), dtype=bool)
    adj[0, 1] = adj[1, 0] = True
    with pytest.raises(GraphError) as info:
        graphs.require_connected(adj)
    assert str(info.value) == (
        "graph is disconnected: 2 components; the average is unreachable; "
        "increase the radius/k/p or choose another topology"
    )
    assert isinstance(info.value, ValueError)


def test_check_adjacency_rejects_malformed() -> None:
    with pytest.raises(GraphError, match="square"):
        graphs.check_adjacency(np.zeros((2, 3), dtype=bool))
    with pytest.raises(GraphError, match="self loop at node 1"):
        graphs.check_adjacency(np.diag([False, True]))
    with pytest.raises(GraphError, match="not symmetric"):
        graphs.check_adjacency(np.triu(np.ones((3, 3), dtype=bool), 1))
    with pytest.raises(GraphError, match="0/1"):
        graphs.check_adjacency(np.full((2, 2), 0.5))
    assert graphs.check_adjacency(np.array([[0, 1], [1, 0]])).dtype == bool


def test_neighbors_sorted_and_checked() -> None:
    adj = graphs.from_edge_list("3 0\n0 1\n2 0\n", 4)
    assert graphs.neighbors(adj, 0) == [1, 2, 3]
    with pytest.raises(GraphError, match="node 4 is not in the graph"):
        graphs.neighbors(adj, 4)


def test_laplacian() -> None:
    adj = graphs.random_geometric(RNG_POSITIONS, 0.3)
    L = graphs.laplacian(adj)
    np.testing.assert_array_equal(L, L.T)
    np.testing.assert_allclose(L.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_array_equal(np.diag(L), graphs.degrees(adj))
    lam = np.linalg.eigvalsh(L)
    assert abs(lam[0]) < 1e-10 and lam[1] > 1e-6  # connected: λ₂ > 0
