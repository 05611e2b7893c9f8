"""Finite-horizon Riccati recursions with tracking (eq. Riccati and Theorem 1).

For cost sum_{t=1}^T |y_t|_Q - 2 q_t' y_t + sum_{t=1}^{T-1} |v_t|_R with y_{t+1} = A y_t + B v_t,
the optimal law is v_t = theta_t y_t + L_t g_{t+1}, with g_T = q_T and
g_t = (A + B theta_t)' g_{t+1} + q_t. Arrays are 0-based: index k is time t = k + 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.errors import ConfigError

__all__ = ["Gains", "riccati", "corrections", "correction_operator", "stationary", "check_finite",
           "check_gains"]


@dataclass(frozen=True)
class Gains:
    """P: (T, d_x, d_x); theta, L: (T-1, d_u, d_x|d_x); closed: (T-1, d_x, d_x)."""

    P: np.ndarray
    theta: np.ndarray
    L: np.ndarray
    closed: np.ndarray


def check_finite(step: int, *arrays: np.ndarray) -> None:
    """ConfigError of the cost when a recursion's weights or gains at ``step`` overflow (a
    product of the weights, dynamics and factors too large for float64: numpy's "array must not
    contain infs or NaNs" traceback, or a cost of nan, before)."""
    if not all(np.isfinite(a).all() for a in arrays):
        raise ConfigError("cost", f"the Riccati recursion overflows at step {step + 1} (a product of "
                                  "the weights, dynamics and factors): expected smaller values")


def check_gains(P: np.ndarray, theta: np.ndarray, L: np.ndarray, S: np.ndarray | None = None) -> None:
    """:func:`check_finite` of a whole recursion at once (vectorized, the step found only on
    failure: a test per step was a quarter of the recursion's time), and of its S_k (T - 1 of
    them) if given: solve() of an overflowed S gave finite zeros, the gains of u = 0."""
    bad = ~(np.isfinite(P).all(axis=(1, 2)))
    bad[:-1] |= ~(np.isfinite(theta).all(axis=(1, 2)) & np.isfinite(L).all(axis=(1, 2)))
    if S is not None:
        bad[:-1] |= ~np.isfinite(S).all(axis=(1, 2))
    if bad.any():
        check_finite(int(np.flatnonzero(bad)[-1]), P[bad], theta[bad[:-1]], L[bad[:-1]], np.array(np.nan))


def riccati(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, T: int) -> Gains:
    """Backward recursion with P_T = Q_T."""
    d_x, d_u = B.shape
    P = np.empty((T, d_x, d_x))
    theta = np.empty((max(T - 1, 0), d_u, d_x))
    L = np.empty((max(T - 1, 0), d_u, d_x))
    closed = np.empty((max(T - 1, 0), d_x, d_x))
    P[T - 1] = Q
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow: check_finite's error
        for k in range(T - 2, -1, -1):
            Pn = P[k + 1]
            S = B.T @ Pn @ B + R
            theta[k] = -np.linalg.solve(S, B.T @ Pn @ A)
            L[k] = np.linalg.solve(S, B.T)
            closed[k] = A + B @ theta[k]
            Pk = Q + A.T @ Pn @ A + A.T @ Pn @ B @ theta[k]
            P[k] = 0.5 * (Pk + Pk.T)
        if T:
            check_gains(P, theta, L, B.T @ P[1:] @ B + R)
    return Gains(P=P, theta=theta, L=L, closed=closed)


def corrections(gains: Gains, q: np.ndarray) -> np.ndarray:
    """Correction signals g_1..g_T from linear terms q (T, d_x)."""
    T = q.shape[0]
    g = np.empty_like(q)
    g[T - 1] = q[T - 1]
    for k in range(T - 2, -1, -1):
        g[k] = gains.closed[k].T @ g[k + 1] + q[k]
    return g


def correction_operator(gains: Gains, Q: np.ndarray) -> np.ndarray:
    """G_t with g_t = G_t dr for a reference constant in time (q_t = Q dr): (T, d_x, d_x)."""
    T = gains.P.shape[0]
    G = np.empty_like(gains.P)
    G[T - 1] = Q
    for k in range(T - 2, -1, -1):
        G[k] = gains.closed[k].T @ G[k + 1] + Q
    return G


def stationary(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
               tol: float = 1e-12, max_iter: int = 100_000) -> np.ndarray:
    """Infinite-horizon limit of the recursion (iterate until P stops changing)."""
    P = Q.copy()
    for _ in range(max_iter):
        S = B.T @ P @ B + R
        Pn = Q + A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A)
        Pn = 0.5 * (Pn + Pn.T)
        if np.max(np.abs(Pn - P)) <= tol * max(1.0, np.max(np.abs(Pn))):
            return Pn
        P = Pn
    raise RuntimeError("Riccati recursion did not converge; is (A, B) stabilizable?")
