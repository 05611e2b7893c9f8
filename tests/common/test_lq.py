"""Theorem 1 and its exact form against the centralized joint LQ (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from deepteams.common.control.riccati import riccati, stationary
from deepteams.common.model.generate import random_scenario
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("dims", [(2, 2), (3, 1), (1, 2)])
def test_decomposed_equals_centralized_optimum(seed: int, dims: tuple[int, int]) -> None:
    d_x, d_u = dims
    sc = random_scenario(seed, n=5, T=10, d_x=d_x, d_u=d_u)
    mu = float(np.mean(sc.alpha**2 / sc.gamma))
    assert abs(mu - 1.0) > 1e-3  # heterogeneous factors: the case Theorem 1 as printed misses
    dec = simulate(sc, "decomposed")
    cen = simulate(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    np.testing.assert_allclose(dec.x, cen.x, atol=1e-9)
    np.testing.assert_allclose(dec.u, cen.u, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_decomposed_feedback_is_the_joint_optimal_feedback_under_noise(seed: int) -> None:
    sc = random_scenario(seed, n=4, T=8, noise_std=0.3)
    dec = simulate(sc, "decomposed")
    cen = simulate(sc, "centralized")
    np.testing.assert_allclose(dec.x, cen.x, atol=1e-9)
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_paper_form_is_exact_when_mu_is_one(seed: int) -> None:
    sc = random_scenario(seed, n=5, T=10, mu_one=True)
    assert float(np.mean(sc.alpha**2 / sc.gamma)) == pytest.approx(1.0, abs=1e-12)
    paper = simulate(sc, "paper")
    cen = simulate(sc, "centralized")
    assert paper.cost == pytest.approx(cen.cost, rel=1e-9)


def test_paper_form_is_strictly_worse_when_mu_is_not_one() -> None:
    gaps = []
    for seed in range(5):
        sc = random_scenario(seed, n=5, T=10)
        paper = simulate(sc, "paper").cost
        opt = simulate(sc, "centralized").cost
        assert paper >= opt * (1 - 1e-12)
        gaps.append((paper - opt) / opt)
    assert max(gaps) > 1e-3, gaps


def test_example1_decomposed_matches_centralized_and_reaches_target() -> None:
    sc = load("example1", overrides={"team.n": 12})
    dec = simulate(sc, "decomposed")
    cen = simulate(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    np.testing.assert_allclose(dec.xbar[-1], [2.0, 2.0], atol=1e-2)


@pytest.mark.parametrize("seed", range(4))
def test_riccati_limit_matches_scipy_dare(seed: int) -> None:
    rng = np.random.default_rng(seed)
    A = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    M = rng.standard_normal((3, 3))
    Q = M @ M.T + 0.1 * np.eye(3)
    R = np.diag(rng.uniform(0.5, 2.0, 2))
    P_inf = scipy.linalg.solve_discrete_are(A, B, Q, R)
    np.testing.assert_allclose(stationary(A, B, Q, R), P_inf, rtol=1e-8, atol=1e-10)
    P = riccati(A, B, Q, R, 400).P[0]
    np.testing.assert_allclose(P, P_inf, rtol=1e-8, atol=1e-10)
    # Residual of the algebraic Riccati equation.
    S = B.T @ P @ B + R
    res = A.T @ P @ A - P + Q - A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A)
    assert np.abs(res).max() < 1e-8 * np.abs(P).max()
