"""Weight designs against matrices computed by hand, on graphs where the two endpoints of an edge
have different degrees (on a star max(d_i, d_j) is always the centre's, which hides a design
that reads one endpoint only). The adjacency matrices are written out here too, not built with
deepteams.common.model.graphs."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from deepteams.consensus import weights


def _adj(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    a = np.zeros((n, n), dtype=bool)
    for i, j in edges:
        a[i, j] = a[j, i] = True
    return a


def _matrix(rows: list[list[Fraction | int]]) -> np.ndarray:
    return np.array([[float(v) for v in row] for row in rows])


# The path 0 - 1 - 2 - 3: degrees 1, 2, 2, 1. Every edge has weight 1 / (1 + 2).
PATH4 = _adj(4, [(0, 1), (1, 2), (2, 3)])
PATH4_METROPOLIS = _matrix([
    [Fraction(2, 3), Fraction(1, 3), 0, 0],
    [Fraction(1, 3), Fraction(1, 3), Fraction(1, 3), 0],
    [0, Fraction(1, 3), Fraction(1, 3), Fraction(1, 3)],
    [0, 0, Fraction(1, 3), Fraction(2, 3)],
])

# A kite: the triangle 0 1 2 with a tail 2 - 3 - 4; degrees 2, 2, 3, 2, 1. The larger degree is
# the second endpoint of (0, 2) and (1, 2) and the first of (2, 3).
KITE = _adj(5, [(0, 1), (0, 2), (1, 2), (2, 3), (3, 4)])
KITE_METROPOLIS = _matrix([
    [Fraction(5, 12), Fraction(1, 3), Fraction(1, 4), 0, 0],  # 1/(1+2), 1/(1+3)
    [Fraction(1, 3), Fraction(5, 12), Fraction(1, 4), 0, 0],
    [Fraction(1, 4), Fraction(1, 4), Fraction(1, 4), Fraction(1, 4), 0],  # three edges at 1/(1+3)
    [0, 0, Fraction(1, 4), Fraction(5, 12), Fraction(1, 3)],  # 1/(1+3), 1/(1+2)
    [0, 0, 0, Fraction(1, 3), Fraction(2, 3)],
])
# Max-degree: every edge 1 / (d_max + 1) = 1/4.
KITE_MAX_DEGREE = _matrix([
    [Fraction(1, 2), Fraction(1, 4), Fraction(1, 4), 0, 0],
    [Fraction(1, 4), Fraction(1, 2), Fraction(1, 4), 0, 0],
    [Fraction(1, 4), Fraction(1, 4), Fraction(1, 4), Fraction(1, 4), 0],
    [0, 0, Fraction(1, 4), Fraction(1, 2), Fraction(1, 4)],
    [0, 0, 0, Fraction(1, 4), Fraction(3, 4)],
])
# Best constant on the path of 4: the Laplacian's eigenvalues are 2 - 2 cos(k pi / 4), so
# lambda_2 + lambda_max = (2 - sqrt 2) + (2 + sqrt 2) = 4 and the step is 2 / 4 = 1/2.
PATH4_BEST_CONSTANT = _matrix([
    [Fraction(1, 2), Fraction(1, 2), 0, 0],
    [Fraction(1, 2), 0, Fraction(1, 2), 0],
    [0, Fraction(1, 2), 0, Fraction(1, 2)],
    [0, 0, Fraction(1, 2), Fraction(1, 2)],
])


@pytest.mark.parametrize(("adj", "expected"), [(PATH4, PATH4_METROPOLIS), (KITE, KITE_METROPOLIS)],
                         ids=["path4", "kite"])
def test_metropolis_by_hand(adj: np.ndarray, expected: np.ndarray) -> None:
    np.testing.assert_allclose(weights.metropolis(adj), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(weights.design("metropolis", adj), expected, rtol=0, atol=1e-15)


def test_metropolis_on_a_relabelled_kite_is_the_relabelled_matrix() -> None:
    """The design does not depend on which endpoint of an edge comes first."""
    perm = np.array([4, 2, 0, 3, 1])  # node k of the new graph is node perm[k] of the kite
    adj = KITE[np.ix_(perm, perm)]
    np.testing.assert_allclose(weights.metropolis(adj), KITE_METROPOLIS[np.ix_(perm, perm)],
                               rtol=0, atol=1e-15)


def test_max_degree_by_hand() -> None:
    np.testing.assert_allclose(weights.max_degree(KITE), KITE_MAX_DEGREE, rtol=0, atol=1e-15)


def test_best_constant_by_hand() -> None:
    np.testing.assert_allclose(weights.best_constant(PATH4), PATH4_BEST_CONSTANT, rtol=0, atol=1e-12)
