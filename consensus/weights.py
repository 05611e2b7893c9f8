"""Consensus weight matrices for a communication graph.

A weight design maps an adjacency matrix (n, n) to a symmetric, doubly stochastic ``W``
(n, n) whose off-diagonal support is the graph's edges, so that ``z <- W z`` converges to the
average ``11ᵀz/n`` at the rate of the second largest eigenvalue modulus (SLEM) of ``W``.
Every design checks its result with :func:`check_doubly_stochastic` before returning it.

>>> from deepteams.common.model.graphs import path
>>> metropolis(path(3))
array([[0.66666667, 0.33333333, 0.        ],
       [0.33333333, 0.33333333, 0.33333333],
       [0.        , 0.33333333, 0.66666667]])
>>> best_constant(path(3))
array([[0.5, 0.5, 0. ],
       [0.5, 0. , 0.5],
       [0. , 0.5, 0.5]])
"""

from __future__ import annotations

import numpy as np

from deepteams.common.errors import GraphError
from deepteams.common.model.graphs import check_adjacency, degrees, laplacian, require_connected

__all__ = [
    "WEIGHTS",
    "best_constant",
    "check_doubly_stochastic",
    "design",
    "edge_weights",
    "fastest",
    "from_edge_weights",
    "max_degree",
    "metropolis",
]

WEIGHTS: tuple[str, ...] = ("metropolis", "max-degree", "best-constant", "fastest")
"""Names accepted by :func:`design`."""


def check_doubly_stochastic(
    W: np.ndarray, adj: np.ndarray, tol: float = 1e-12, *, symmetric: bool = True
) -> np.ndarray:
    """Return ``W`` (float, shape (n, n)) if it is a valid consensus matrix for ``adj``.

    Raises GraphError if a row or column does not sum to 1 within ``tol``, if ``W`` has a
    nonzero entry off the diagonal where ``adj`` has no edge, or (with ``symmetric``) if
    ``W`` is not symmetric within ``tol``.
    """
    a = check_adjacency(adj)
    M = np.asarray(W, dtype=float)
    if M.shape != a.shape:
        raise GraphError(f"weight matrix has shape {M.shape}, the graph needs {a.shape}")
    if not np.all(np.isfinite(M)):
        raise GraphError("weight matrix contains NaN or inf; check the design's inputs")
    for axis, what in ((1, "row"), (0, "column")):
        err = np.abs(M.sum(axis=axis) - 1.0)
        if np.max(err) > tol:
            i = int(np.argmax(err))
            raise GraphError(
                f"weight matrix {what} {i} sums to {1.0 + float(M.sum(axis=axis)[i] - 1.0)!r},"
                f" not 1 (tol {tol:g}); set the diagonal to 1 minus the off-diagonal sum"
            )
    outside = ~a & ~np.eye(a.shape[0], dtype=bool) & (np.abs(M) > tol)
    if np.any(outside):
        i, j = (int(v) for v in np.argwhere(outside)[0])
        raise GraphError(
            f"weight W[{i}, {j}] = {M[i, j]:.3g} but agents {i} and {j} are not linked; "
            "weights may only sit on edges and the diagonal"
        )
    if symmetric and np.max(np.abs(M - M.T)) > tol:
        i, j = (int(v) for v in np.unravel_index(np.argmax(np.abs(M - M.T)), M.shape))
        raise GraphError(
            f"weight matrix is not symmetric: W[{i}, {j}] = {M[i, j]:.6g} but "
            f"W[{j}, {i}] = {M[j, i]:.6g}; use one weight per edge"
        )
    return M


def _edges(adj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge endpoints ``(i, j)`` with ``i < j``, each shape (E,)."""
    i, j = np.nonzero(np.triu(adj, k=1))
    return i, j


def from_edge_weights(adj: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``W = I - Σ_e w_e (e_i - e_j)(e_i - e_j)ᵀ`` for edge weights ``w`` (E,), shape (n, n).

    Edges are ordered as ``np.nonzero(np.triu(adj, 1))``; rows sum to 1 by construction.

    >>> from deepteams.common.model.graphs import path
    >>> from_edge_weights(path(3), np.array([0.5, 0.25]))
    array([[0.5 , 0.5 , 0.  ],
           [0.5 , 0.25, 0.25],
           [0.  , 0.25, 0.75]])
    """
    a = check_adjacency(adj)
    i, j = _edges(a)
    w = np.asarray(w, dtype=float)
    if w.shape != i.shape:
        raise GraphError(f"need one weight per edge, shape {i.shape}, found {w.shape}")
    W = np.zeros(a.shape)
    W[i, j] = w
    W[j, i] = w
    np.fill_diagonal(W, 1.0 - W.sum(axis=1))
    return W


def edge_weights(W: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """Edge weights ``W[i, j]`` (E,) of a weight matrix; inverse of :func:`from_edge_weights`."""
    i, j = _edges(check_adjacency(adj))
    return np.asarray(W, dtype=float)[i, j]


def _slem(W: np.ndarray) -> float:
    n = W.shape[0]
    return float(np.max(np.abs(np.linalg.eigvalsh(W - 1.0 / n))))


def metropolis(adj: np.ndarray) -> np.ndarray:
    """Metropolis-Hastings weights ``W_ij = 1 / (1 + max(d_i, d_j))`` on edges, shape (n, n).

    Needs only the neighbours' degrees, so each agent can compute its row locally.
    """
    a = require_connected(adj)
    d = degrees(a)
    i, j = _edges(a)
    W = from_edge_weights(a, 1.0 / (1.0 + np.maximum(d[i], d[j])))
    return check_doubly_stochastic(W, a)


def max_degree(adj: np.ndarray) -> np.ndarray:
    """Constant edge weight ``1 / (d_max + 1)``: ``W = I - L / (d_max + 1)``, shape (n, n).

    The ``+ 1`` keeps the smallest eigenvalue above -1, so it converges on bipartite graphs.

    >>> from deepteams.common.model.graphs import star
    >>> max_degree(star(3))
    array([[0.33333333, 0.33333333, 0.33333333],
           [0.33333333, 0.66666667, 0.        ],
           [0.33333333, 0.        , 0.66666667]])
    """
    a = require_connected(adj)
    d_max = int(degrees(a).max())
    i, _ = _edges(a)
    W = from_edge_weights(a, np.full(i.shape, 1.0 / (d_max + 1)))
    return check_doubly_stochastic(W, a)


def _best_constant_step(adj: np.ndarray) -> float:
    """``a = 2 / (λ_2(L) + λ_n(L))``, the constant edge weight minimizing the SLEM."""
    lam = np.linalg.eigvalsh(laplacian(adj))
    return 0.0 if lam.size < 2 else 2.0 / (lam[1] + lam[-1])


def best_constant(adj: np.ndarray) -> np.ndarray:
    """Best constant edge weight: ``W = I - a L`` with ``a = 2 / (λ_2(L) + λ_n(L))``.

    The SLEM is ``(λ_n - λ_2) / (λ_n + λ_2)`` (Xiao & Boyd 2004); shape (n, n).
    """
    a = require_connected(adj)
    i, _ = _edges(a)
    W = from_edge_weights(a, np.full(i.shape, _best_constant_step(a)))
    return check_doubly_stochastic(W, a)


def _barrier_blocks(s: float, w: np.ndarray, adj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two LMI blocks ``sI - (W - J)`` and ``sI + (W - J)``, each (n, n), ``J = 11ᵀ/n``."""
    n = adj.shape[0]
    M = from_edge_weights(adj, w) - 1.0 / n
    eye = np.eye(n)
    return s * eye - M, s * eye + M


def _log_barrier(t: float, s: float, w: np.ndarray, adj: np.ndarray) -> float:
    """``t s - log det(sI - W + J) - log det(sI + W - J)``; ``inf`` outside the feasible set."""
    total = t * s
    for S in _barrier_blocks(s, w, adj):
        try:
            total -= 2.0 * float(np.sum(np.log(np.diag(np.linalg.cholesky(S)))))
        except np.linalg.LinAlgError:
            return np.inf
    return total


def _newton_step(
    t: float, s: float, w: np.ndarray, adj: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Gradient (E+1,) and Newton direction (E+1,) of the barrier in ``x = (s, w)``.

    With ``a_e = e_i - e_j`` the blocks are ``S₁ = (s-1)I + J + Σ w_e a_e a_eᵀ`` and
    ``S₂ = (s+1)I - J - Σ w_e a_e a_eᵀ``, so with ``Pₖ = Sₖ⁻¹`` the Hessian in ``w`` is
    ``(a_eᵀP₁a_f)² + (a_eᵀP₂a_f)²``: a few (n, E) products, no (n², E) tensors.
    """
    grad = np.empty(w.size + 1)
    hess = np.empty((w.size + 1, w.size + 1))
    grad[0], hess[0, 0] = t, 0.0
    grad[1:], hess[0, 1:], hess[1:, 1:] = 0.0, 0.0, 0.0
    for sign, S in zip((1.0, -1.0), _barrier_blocks(s, w, adj), strict=True):
        P = np.linalg.inv(S)
        PA = P[:, i] - P[:, j]  # P a_e, shape (n, E)
        Q = PA[i] - PA[j]  # a_eᵀ P a_f, shape (E, E)
        grad[0] -= np.trace(P)
        grad[1:] -= sign * np.diag(Q)
        hess[0, 0] += np.sum(P * P)
        hess[0, 1:] += sign * np.sum(PA * PA, axis=0)
        hess[1:, 1:] += Q * Q
    hess[1:, 0] = hess[0, 1:]
    return grad, np.linalg.solve(hess, -grad)


def _center(
    t: float, s: float, w: np.ndarray, adj: np.ndarray, i: np.ndarray, j: np.ndarray, budget: int
) -> tuple[float, np.ndarray, int]:
    """Damped Newton on the barrier at ``t`` from a feasible ``(s, w)``; returns the new
    point and the number of steps taken (0 if no step could be made)."""
    phi = _log_barrier(t, s, w, adj)
    for used in range(budget):
        try:
            grad, dx = _newton_step(t, s, w, adj, i, j)
        except np.linalg.LinAlgError:
            return s, w, used
        decrement = float(-grad @ dx)
        if decrement < 1e-10:
            return s, w, used + 1
        alpha = 1.0
        while True:
            trial = _log_barrier(t, s + alpha * dx[0], w + alpha * dx[1:], adj)
            if trial <= phi - 0.25 * alpha * decrement:
                break
            alpha *= 0.5
            if alpha < 1e-12:
                return s, w, used
        s, w, phi = s + alpha * dx[0], w + alpha * dx[1:], trial
        if decrement < 1e-6:
            return s, w, used + 1
    return s, w, budget


def fastest(adj: np.ndarray, iters: int = 200, tol: float = 1e-9) -> np.ndarray:
    """Fastest distributed linear averaging weights (Xiao & Boyd 2004), shape (n, n).

    Minimizes the SLEM ``s = ‖W - 11ᵀ/n‖₂`` over symmetric ``W`` with ``W1 = 1`` and the
    graph's sparsity (edge weights may be negative), written as the SDP
    ``min s  s.t.  -sI ⪯ W - 11ᵀ/n ⪯ sI`` and solved by a log-barrier interior-point method
    (Newton steps in the E+1 unknowns ``(s, w)``), started from the better of Metropolis and
    best-constant weights. Stops when the duality gap ``2n / t`` is below ``tol`` or after
    ``iters`` Newton steps; returns the best iterate by exact SLEM, so the result is never
    worse than either start. Each step costs O(n³ + n E²).
    """
    a = require_connected(adj)
    i, j = _edges(a)
    start = min((metropolis(a), best_constant(a)), key=_slem)
    w_best, slem_best = edge_weights(start, a), _slem(start)
    if i.size == 0 or slem_best <= tol:
        return start
    s = slem_best + 0.1 * (1.0 - slem_best) + 1e-3  # strictly feasible
    w = w_best.copy()
    m = 2 * a.shape[0]  # barrier parameter: the order of the two LMI blocks together
    t = m / s
    budget = iters
    while budget > 0:
        s, w, used = _center(t, s, w, a, i, j, budget)
        budget -= used
        exact = _slem(from_edge_weights(a, w))
        if exact < slem_best:
            w_best, slem_best = w.copy(), exact
        if m / t < tol or used == 0:
            break
        t *= 20.0
    return check_doubly_stochastic(from_edge_weights(a, w_best), a)


def design(name: str, adj: np.ndarray) -> np.ndarray:
    """Weight matrix (n, n) of the design ``name`` (one of :data:`WEIGHTS`) for ``adj``.

    >>> from deepteams.common.model.graphs import complete
    >>> design("max-degree", complete(2))
    array([[0.5, 0.5],
           [0.5, 0.5]])
    """
    designs = {
        "metropolis": metropolis,
        "max-degree": max_degree,
        "best-constant": best_constant,
        "fastest": fastest,
    }
    if name not in designs:
        raise GraphError(f"unknown weight design {name!r}; choose one of {', '.join(WEIGHTS)}")
    return designs[name](adj)
