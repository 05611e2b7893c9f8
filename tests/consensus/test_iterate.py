"""Tests for deepteams.consensus.iterate: matrix form vs per-node form, Chebyshev rounds."""

from __future__ import annotations

from itertools import islice

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import chebyshev as cheb

from deepteams.common.errors import ConfigError, DimensionError
from deepteams.common.model import graphs
from deepteams.consensus import iterate, weights
from deepteams.consensus.analysis import predicted_rounds, slem


def _cases() -> dict[str, np.ndarray]:
    x = np.random.default_rng(2).random((25, 2))
    return {
        "ring12-metropolis": weights.metropolis(graphs.ring(12)),
        "grid16-best-constant": weights.best_constant(graphs.grid(16)),
        "star8-max-degree": weights.max_degree(graphs.star(8)),
        "geometric25-fastest": weights.fastest(
            graphs.random_geometric(x, 0.35)
        ),  # negative weights
        "knn25-metropolis": weights.metropolis(graphs.k_nearest(x, 3)),
    }


CASES = _cases()


def initial(n: int, m: int | None = None, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=n if m is None else (n, m))


# --------------------------------------------------------------------------- matrix form


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("m", [None, 3])
def test_plain_is_matrix_power(case: str, m: int | None) -> None:
    W = CASES[case]
    z0 = initial(W.shape[0], m)
    for K in (0, 1, 7, 40):
        np.testing.assert_allclose(
            iterate.plain(W, z0, K), np.linalg.matrix_power(W, K) @ z0, rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("rho_scale", [1.0, 0.9, 1.05])
def test_chebyshev_is_chebyshev_polynomial(case: str, rho_scale: float) -> None:
    # oracle: z_K = T_K(W/ρ) z_0 / T_K(1/ρ), evaluated on the eigen-decomposition of W
    W = CASES[case]
    rho = min(rho_scale * slem(W), 0.999)
    lam, U = np.linalg.eigh(W)
    z0 = initial(W.shape[0], 2)
    for K in (1, 2, 5, 30):
        coef = np.zeros(K + 1)
        coef[K] = 1.0
        p = cheb.chebval(lam / rho, coef) / cheb.chebval(1.0 / rho, coef)
        expected = U @ (p[:, None] * (U.T @ z0))
        np.testing.assert_allclose(iterate.chebyshev(W, z0, K, rho), expected, rtol=0, atol=1e-10)


def test_chebyshev_omegas() -> None:
    rho = 0.9
    om = iterate.chebyshev_omegas(rho, 200)
    assert om.shape == (200,)
    assert om[0] == 1.0
    assert om[1] == pytest.approx(2.0 / (2.0 - rho**2))
    np.testing.assert_allclose(om[2:], 1.0 / (1.0 - rho**2 * om[1:-1] / 4.0))
    assert om[-1] == pytest.approx(2.0 / (1.0 + np.sqrt(1.0 - rho**2)), rel=1e-12)
    assert np.all(np.diff(om[1:]) <= 0)
    np.testing.assert_array_equal(iterate.chebyshev_omegas(0.0, 5), np.ones(5))
    assert iterate.chebyshev_omegas(0.5, 0).shape == (0,)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("rho_scale", [1.0, 0.5, 1.1])
def test_average_is_preserved(case: str, rho_scale: float) -> None:
    W = CASES[case]
    z0 = initial(W.shape[0], 4, seed=3) + 5.0
    rho = min(rho_scale * slem(W), 0.999)
    for K in (1, 2, 17, 200):
        np.testing.assert_allclose(
            iterate.plain(W, z0, K).mean(axis=0), z0.mean(axis=0), atol=1e-12
        )
        np.testing.assert_allclose(
            iterate.chebyshev(W, z0, K, rho).mean(axis=0), z0.mean(axis=0), atol=1e-12
        )


@pytest.mark.parametrize("case", sorted(CASES))
def test_both_converge_to_the_average(case: str) -> None:
    W = CASES[case]
    z0 = initial(W.shape[0])
    avg = np.full_like(z0, z0.mean())
    K = predicted_rounds(W, 1e-10)
    np.testing.assert_allclose(iterate.plain(W, z0, K), avg, atol=1e-9)
    K = predicted_rounds(W, 1e-10, accel="chebyshev")
    np.testing.assert_allclose(iterate.chebyshev(W, z0, K), avg, atol=1e-9)


def test_chebyshev_defaults_to_the_slem() -> None:
    W = CASES["grid16-best-constant"]
    z0 = initial(16)
    np.testing.assert_array_equal(iterate.chebyshev(W, z0, 9), iterate.chebyshev(W, z0, 9, slem(W)))


@pytest.mark.parametrize("accel", [None, "chebyshev"])
def test_iterates_match_closed_forms(accel: str | None) -> None:
    W = CASES["knn25-metropolis"]
    z0 = initial(25, 2)
    run = iterate.plain if accel is None else iterate.chebyshev
    for K, z in enumerate(islice(iterate.iterates(W, z0, accel=accel), 25)):
        np.testing.assert_allclose(z, run(W, z0, K), rtol=0, atol=1e-14)


# --------------------------------------------------------------------------- per-node form


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("accel", [None, "chebyshev"])
@pytest.mark.parametrize("m", [None, 3])
def test_run_nodes_equals_matrix_form(case: str, accel: str | None, m: int | None) -> None:
    W = CASES[case]
    z0 = initial(W.shape[0], m, seed=4)
    K = 60
    expected = iterate.plain(W, z0, K) if accel is None else iterate.chebyshev(W, z0, K, slem(W))
    got = iterate.run_nodes(W, z0, K, accel=accel)
    assert got.shape == z0.shape
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_run_nodes_with_rho_estimate() -> None:
    W = CASES["ring12-metropolis"]
    z0 = initial(12, 2)
    np.testing.assert_allclose(
        iterate.run_nodes(W, z0, 30, accel="chebyshev", rho=0.95),
        iterate.chebyshev(W, z0, 30, 0.95),
        rtol=0,
        atol=1e-12,
    )


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 10), K=st.integers(0, 25))
def test_run_nodes_equals_matrix_form_on_random_graphs(seed: int, n: int, K: int) -> None:
    upper = np.triu(np.random.default_rng(seed).random((n, n)) < 0.4, 1)
    adj = graphs.require_connected(upper | upper.T | graphs.path(n))
    W = weights.metropolis(adj) if seed % 2 else weights.best_constant(adj)
    z0 = initial(n, 2, seed=seed)
    np.testing.assert_allclose(iterate.run_nodes(W, z0, K), iterate.plain(W, z0, K), atol=1e-12)
    np.testing.assert_allclose(
        iterate.run_nodes(W, z0, K, accel="chebyshev"), iterate.chebyshev(W, z0, K), atol=1e-12
    )


def test_run_nodes_single_agent() -> None:
    np.testing.assert_array_equal(iterate.run_nodes(np.eye(1), np.array([2.5]), 3), [2.5])


def test_node_step() -> None:
    own, prev = np.array([1.0, 2.0]), np.array([0.0, 4.0])
    w_nbr, values = np.array([0.25, 0.25]), np.array([[3.0, 0.0], [5.0, 2.0]])
    mixed = 0.5 * own + 0.25 * values[0] + 0.25 * values[1]
    np.testing.assert_allclose(iterate.node_step(0.5, own, w_nbr, values), mixed)
    np.testing.assert_allclose(
        iterate.node_step(0.5, own, w_nbr, values, prev, omega=1.5), 1.5 * mixed - 0.5 * prev
    )
    # an isolated agent of a one-agent swarm keeps its value
    np.testing.assert_array_equal(iterate.node_step(1.0, own, np.empty(0), np.empty((0, 2))), own)
    with pytest.raises(ConfigError, match="prev_own: needed when omega"):
        iterate.node_step(0.5, own, w_nbr, values, None, omega=1.2)


# --------------------------------------------------------------------------- acceleration


def rounds_to(iterator, avg: np.ndarray, tol: float, limit: int) -> int:
    """First k with max|z_k - avg| <= tol max|z_0 - avg|."""
    e0 = np.max(np.abs(next(iterator) - avg))
    for k, z in enumerate(iterator, start=1):
        if np.max(np.abs(z - avg)) <= tol * e0:
            return k
        if k >= limit:
            break
    raise AssertionError(f"no convergence to {tol} within {limit} rounds")


def test_chebyshev_is_ten_times_faster_on_ring_100() -> None:
    n, tol = 100, 1e-6
    W = weights.metropolis(graphs.ring(n))
    z0 = initial(n, seed=5)
    avg = np.full(n, z0.mean())
    plain = rounds_to(iterate.iterates(W, z0), avg, tol, limit=100_000)
    fast = rounds_to(iterate.iterates(W, z0, accel="chebyshev"), avg, tol, limit=10_000)
    print(
        f"\nring-{n} Metropolis, max error {tol:g} relative: plain {plain} rounds "
        f"(bound {predicted_rounds(W, tol)}), chebyshev {fast} rounds "
        f"(bound {predicted_rounds(W, tol, accel='chebyshev')}); SLEM {slem(W):.6f}"
    )
    assert plain > 5_000
    assert fast < 500
    assert fast < plain / 10


# --------------------------------------------------------------------------- errors


def test_errors_name_the_argument() -> None:
    W = CASES["ring12-metropolis"]
    with pytest.raises(DimensionError, match=r"z0: expected shape \(12,\) or \(12, m\)"):
        iterate.plain(W, np.zeros(5), 3)
    with pytest.raises(DimensionError, match=r"W: expected shape \(n, n\)"):
        iterate.plain(np.ones((2, 3)), np.zeros(2), 3)
    with pytest.raises(ConfigError, match="K: number of rounds"):
        iterate.plain(W, np.zeros(12), -1)
    with pytest.raises(ConfigError, match=r"rho: SLEM estimate must be in \[0, 1\)"):
        iterate.chebyshev(W, np.zeros(12), 3, rho=1.0)
    with pytest.raises(ConfigError, match="accel: unknown acceleration 'nesterov'"):
        iterate.run_nodes(W, np.zeros(12), 3, accel="nesterov")
