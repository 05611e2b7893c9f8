"""Tests for deepteams.consensus.analysis: SLEM, predicted rounds, error bounds vs measured."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepteams.common.errors import ConfigError, GraphError
from deepteams.common.model import graphs
from deepteams.consensus import analysis, iterate, weights


def _cases() -> dict[str, np.ndarray]:
    x = np.random.default_rng(3).random((30, 2))
    return {
        "ring20-metropolis": weights.metropolis(graphs.ring(20)),
        "path10-best-constant": weights.best_constant(graphs.path(10)),
        "grid20-max-degree": weights.max_degree(graphs.grid(20)),
        "geometric30-fastest": weights.fastest(graphs.random_geometric(x, 0.3)),
        "er30-metropolis": weights.metropolis(graphs.erdos_renyi(30, 0.2, seed=2)),
    }


CASES = _cases()


def relative_error(z: np.ndarray, z0: np.ndarray) -> float:
    avg = z0.mean(axis=0)
    return float(np.linalg.norm(z - avg) / np.linalg.norm(z0 - avg))


def slowest_mode(W: np.ndarray) -> np.ndarray:
    """Eigenvector of W - 11ᵀ/n whose eigenvalue has the largest modulus (the worst z0)."""
    lam, U = np.linalg.eigh(W - 1.0 / W.shape[0])
    return U[:, np.argmax(np.abs(lam))]


def test_slem_known_values() -> None:
    n = 10
    # best-constant weights on a path are 1/2 per edge with eigenvalues cos(πk/n)
    assert analysis.slem(weights.best_constant(graphs.path(n))) == pytest.approx(
        math.cos(math.pi / n), abs=1e-12
    )
    assert analysis.slem(weights.metropolis(graphs.complete(n))) == pytest.approx(0.0, abs=1e-12)
    assert analysis.slem(np.eye(3)) == pytest.approx(1.0)  # no mixing at all
    assert analysis.spectral_gap(CASES["ring20-metropolis"]) == pytest.approx(
        1.0 - analysis.slem(CASES["ring20-metropolis"])
    )


def test_slem_of_non_symmetric_is_contraction_factor() -> None:
    shift = np.roll(np.eye(5), 1, axis=1)
    W = 0.5 * np.eye(5) + 0.5 * shift  # doubly stochastic, not symmetric
    s = analysis.slem(W)
    assert s == pytest.approx(np.linalg.norm(W - 1 / 5, 2))
    z0 = np.random.default_rng(0).normal(size=5)
    for K in (1, 5, 20):
        assert relative_error(iterate.plain(W, z0, K), z0) <= analysis.predicted_error(W, K) + 1e-12


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("accel", [None, "chebyshev"])
def test_measured_error_within_bound(case: str, accel: str | None) -> None:
    W = CASES[case]
    n = W.shape[0]
    starts = [slowest_mode(W), np.random.default_rng(1).normal(size=(n, 3)), np.eye(n)[0]]
    for z0 in starts:
        for K in (1, 2, 5, 10, 50, 200):
            run = iterate.plain(W, z0, K) if accel is None else iterate.chebyshev(W, z0, K)
            assert (
                relative_error(run, z0)
                <= analysis.predicted_error(W, K, accel) * (1 + 1e-9) + 1e-13
            )


@pytest.mark.parametrize("case", sorted(CASES))
def test_plain_bound_is_tight_on_slowest_mode(case: str) -> None:
    W = CASES[case]
    z0 = slowest_mode(W)
    for K in (1, 10, 40):
        assert relative_error(iterate.plain(W, z0, K), z0) == pytest.approx(
            analysis.predicted_error(W, K), rel=1e-8
        )


@pytest.mark.parametrize("rho_scale", [0.8, 0.97, 1.0, 1.02])
def test_chebyshev_bound_with_wrong_rho(rho_scale: float) -> None:
    W = CASES["grid20-max-degree"]
    rho = min(rho_scale * analysis.slem(W), 0.999)
    for z0 in (slowest_mode(W), np.random.default_rng(2).normal(size=20)):
        for K in (1, 3, 10, 30, 100):
            measured = relative_error(iterate.chebyshev(W, z0, K, rho), z0)
            assert measured <= analysis.predicted_error(W, K, "chebyshev", rho) * (1 + 1e-9) + 1e-13


def test_chebyshev_bound_formula() -> None:
    W = CASES["path10-best-constant"]
    rho = analysis.slem(W)
    r = (1 - math.sqrt(1 - rho**2)) / rho
    for K in (1, 4, 25):
        assert analysis.predicted_error(W, K, "chebyshev") == pytest.approx(
            2 * r**K / (1 + r ** (2 * K))
        )
        assert analysis.predicted_error(W, K, "chebyshev") == pytest.approx(
            1 / math.cosh(K * math.acosh(1 / rho))
        )
    assert analysis.predicted_error(W, 0, "chebyshev") == 1.0
    assert analysis.predicted_error(W, 10_000, "chebyshev") == 0.0  # underflows, no overflow


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("accel", [None, "chebyshev"])
@pytest.mark.parametrize("tol", [1e-2, 1e-6, 1e-12])
def test_predicted_rounds_is_smallest_sufficient(case: str, accel: str | None, tol: float) -> None:
    W = CASES[case]
    K = analysis.predicted_rounds(W, tol, accel)
    assert analysis.predicted_error(W, K, accel) <= tol
    assert K == 0 or analysis.predicted_error(W, K - 1, accel) > tol
    if accel is None:
        assert math.ceil(math.log(tol) / math.log(analysis.slem(W))) == K


def test_predicted_rounds_with_small_rho_estimate() -> None:
    W = CASES["ring20-metropolis"]
    rho = 0.9 * analysis.slem(W)
    K = analysis.predicted_rounds(W, 1e-6, "chebyshev", rho)
    assert (
        analysis.predicted_error(W, K, "chebyshev", rho)
        <= 1e-6
        < analysis.predicted_error(W, K - 1, "chebyshev", rho)
    )
    assert analysis.predicted_rounds(W, 1e-6, "chebyshev") < K  # a wrong estimate costs rounds


def test_predicted_rounds_edge_cases() -> None:
    W = weights.metropolis(graphs.complete(4))  # = 11ᵀ/4: exact after one round
    assert analysis.predicted_rounds(W, 1e-9) == 1
    assert analysis.predicted_rounds(W, 1e-9, "chebyshev") == 1
    assert analysis.predicted_rounds(CASES["ring20-metropolis"], 1.0) == 0
    assert analysis.predicted_error(3 * np.eye(2), 5_000) == math.inf  # diverges, no overflow
    assert analysis.predicted_error(3 * np.eye(2), 5_000, "chebyshev", 0.5) == math.inf
    with pytest.raises(GraphError, match="do not converge: SLEM = 1"):
        analysis.predicted_rounds(np.eye(3), 1e-3)
    with pytest.raises(ConfigError, match="tol"):
        analysis.predicted_rounds(W, 0.0)
    with pytest.raises(ConfigError, match="accel"):
        analysis.predicted_error(W, 3, accel="heavy-ball")
    with pytest.raises(ConfigError, match="K"):
        analysis.predicted_error(W, -2)


def test_chebyshev_predicted_to_need_about_sqrt_rounds() -> None:
    W = weights.metropolis(graphs.ring(100))
    plain, fast = (
        analysis.predicted_rounds(W, 1e-6),
        analysis.predicted_rounds(W, 1e-6, "chebyshev"),
    )
    assert 10_000 < plain < 11_000
    assert 250 < fast < 300


def test_predicted_rounds_on_a_complete_graph_with_rounding_slem() -> None:
    # Metropolis on K_n is 11'/n up to rounding: a SLEM of ~1e-16, not exactly 0.
    W = weights.metropolis(graphs.complete(30))
    assert analysis.predicted_rounds(W, 1e-14, "chebyshev") >= 1
    assert analysis.predicted_rounds(W, 1e-14) >= 1
