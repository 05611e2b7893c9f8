"""Independent references for the runtime tests: written here from the problem statement, with
no code of deepteams' own solvers (no gauge, no Riccati recursion, no consensus module).

* :func:`joint_lq_open_loop`: Problem 1 for a noiseless, unconstrained, single-phase scenario,
  solved as ONE sparse linear KKT system over the whole joint trajectory (all agents, all steps).
  Without noise the optimal closed loop follows the optimal open-loop trajectory, so any correct
  controller, distributed or not, must reproduce it.
* :func:`cost_as_written`: the team cost in the form the scenario file writes (Example 1's
  ``(1/n) sum_i gamma_i (|x_i - xbar|_Q + |u_i|_R) + |xbar - s|_Qbar + |ubar|_Rbar``).
* :func:`metropolis` and :func:`chebyshev_rounds`: consensus weights from a graph's degrees, and
  K accelerated rounds as the Chebyshev polynomial ``T_K(W/rho) / T_K(1/rho)`` of W evaluated on
  its eigen-decomposition (numpy's own Chebyshev polynomials), not by the three-term recurrence.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.polynomial import chebyshev as cheb

__all__ = ["cost_as_written", "joint_lq_open_loop", "metropolis", "chebyshev_rounds", "slem",
           "ring_adjacency", "grid_adjacency"]


def _file_weights(sc):
    """(alpha, gamma, Q, R, Qbar as written, Rbar, s): the cost's data, with no conversion."""
    if sc.local_reference != "deep_state":
        raise ValueError("the oracle is written for scenarios with local_reference = 'deep_state'")
    Qbar = sc.Qbar if sc.Qbar_input is None else sc.Qbar_input
    return sc.alpha, sc.gamma, sc.Q, sc.R, Qbar, sc.Rbar, sc.s


def cost_as_written(sc, x: np.ndarray, u: np.ndarray) -> float:
    """J = sum_t (1/n) sum_i gamma_i (|x_i - xbar|_Q + |u_i|_R) + |xbar - s_t|_Qbar + |ubar|_Rbar."""
    alpha, gamma, Q, R, Qbar, Rbar, s = _file_weights(sc)
    n = sc.n
    total = 0.0
    for t in range(sc.T):
        xbar = alpha @ x[t] / n
        ubar = alpha @ u[t] / n
        for i in range(n):
            d = x[t, i] - xbar
            total += gamma[i] * (d @ Q @ d + u[t, i] @ R @ u[t, i]) / n
        e = xbar - s[t]
        total += e @ Qbar @ e + ubar @ Rbar @ ubar
    return float(total)


def joint_lq_open_loop(sc) -> tuple[np.ndarray, np.ndarray, float]:
    """(x (T, n, d_x), u (T, n, d_u), cost): the optimal joint trajectory of Problem 1.

    Variables z = (X_2..X_T, U_1..U_{T-1}) with X_t = (x_1..x_n) at time t; X_1 = x0 and
    u_T = 0. The cost is sum_t X_t' Mx X_t - 2 l_t' X_t + U_t' Mu U_t (+ constants) and the
    dynamics are X_{t+1} = (I kron A) X_t + (I kron B) U_t; the stationarity and dynamics
    equations form one sparse symmetric system.
    """
    if sc.noise_std != 0 or sc.constraints is not None or len(sc.phase_starts) > 1:
        raise ValueError("the open-loop oracle needs a noiseless, unconstrained, single-phase scenario")
    alpha, gamma, Q, R, Qbar, Rbar, s = _file_weights(sc)
    n, T, d_x, d_u = sc.n, sc.T, sc.d_x, sc.d_u
    C = np.kron(alpha[None, :] / n, np.eye(d_x))  # X -> xbar
    Cu = np.kron(alpha[None, :] / n, np.eye(d_u))  # U -> ubar
    dev = np.eye(n * d_x) - np.kron(np.ones((n, 1)), C)  # X -> (x_i - xbar)_i
    Mx = dev.T @ np.kron(np.diag(gamma / n), Q) @ dev + C.T @ Qbar @ C
    Mu = np.kron(np.diag(gamma / n), R) + Cu.T @ Rbar @ Cu
    nX, nU = n * d_x, n * d_u
    m = T - 1  # unknown states X_2..X_T and actions U_1..U_{T-1}
    H = sp.block_diag([sp.kron(sp.eye(m), 2 * Mx), sp.kron(sp.eye(m), 2 * Mu)], format="csc")
    g = np.concatenate([(2 * C.T @ Qbar @ s[t]) for t in range(1, T)] + [np.zeros(m * nU)])
    Aj, Bj = np.kron(np.eye(n), sc.A), np.kron(np.eye(n), sc.B)
    # Row block t (t = 1..T-1): X_{t+1} - Aj X_t - Bj U_t = 0, X_1 known.
    E_X = sp.kron(sp.eye(m), sp.eye(nX)) - sp.kron(sp.eye(m, k=-1), Aj)
    E_U = -sp.kron(sp.eye(m), Bj)
    E = sp.hstack([E_X, E_U], format="csc")
    e = np.zeros(m * nX)
    e[:nX] = Aj @ sc.x0.reshape(-1)
    K = sp.bmat([[H, E.T], [E, None]], format="csc")
    sol = spla.spsolve(K, np.concatenate([g, e]))
    z = sol[: m * (nX + nU)]
    x = np.empty((T, n, d_x))
    u = np.zeros((T, n, d_u))
    x[0] = sc.x0
    x[1:] = z[: m * nX].reshape(m, n, d_x)
    u[:-1] = z[m * nX:].reshape(m, n, d_u)
    # The solution satisfies the dynamics it was asked to (a check of this oracle itself).
    for t in range(T - 1):
        np.testing.assert_allclose(x[t + 1], x[t] @ sc.A.T + u[t] @ sc.B.T, rtol=0, atol=1e-9)
    return x, u, cost_as_written(sc, x, u)


def metropolis(adj: np.ndarray) -> np.ndarray:
    """Metropolis-Hastings weights: w_ij = 1 / (1 + max(d_i, d_j)) on edges, the rest on w_ii."""
    a = np.asarray(adj, bool)
    deg = a.sum(axis=1)
    n = a.shape[0]
    W = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j and a[i, j]:
                W[i, j] = 1.0 / (1.0 + max(deg[i], deg[j]))
        W[i, i] = 1.0 - W[i].sum()
    return W


def slem(W: np.ndarray) -> float:
    """Second largest eigenvalue modulus of a symmetric W (eigvalsh, not deepteams' analysis)."""
    lam = np.sort(np.abs(np.linalg.eigvalsh(W)))
    return float(lam[-2])


def chebyshev_rounds(W: np.ndarray, z0: np.ndarray, K: int, rho: float) -> np.ndarray:
    """T_K(W / rho) z0 / T_K(1 / rho) for symmetric W, on W's eigen-decomposition."""
    lam, U = np.linalg.eigh(W)
    coef = np.zeros(K + 1)
    coef[K] = 1.0
    p = cheb.chebval(lam / rho, coef) / cheb.chebval(1.0 / rho, coef)
    return U @ (p[:, None] * (U.T @ z0))


def ring_adjacency(n: int) -> np.ndarray:
    """The cycle 0 - 1 - ... - (n-1) - 0."""
    a = np.zeros((n, n), bool)
    for i in range(n):
        a[i, (i + 1) % n] = a[(i + 1) % n, i] = True
    return a


def grid_adjacency(rows: int, cols: int) -> np.ndarray:
    """The rows x cols lattice, node r * cols + c."""
    n = rows * cols
    a = np.zeros((n, n), bool)
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            if c + 1 < cols:
                a[i, i + 1] = a[i + 1, i] = True
            if r + 1 < rows:
                a[i, i + cols] = a[i + cols, i] = True
    return a
