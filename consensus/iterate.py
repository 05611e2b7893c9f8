"""Consensus rounds: the matrix form and the per-node form of the distributed runtime.

A round replaces every agent's value by a weighted sum of its own and its neighbours'
values, ``z <- W z`` with ``z`` of shape (n,) or (n, m) (m values per agent). Chebyshev
acceleration mixes in the value of the previous round,

    z_{k+1} = ω_{k+1} W z_k + (1 - ω_{k+1}) z_{k-1},
    ω_1 = 1,  ω_2 = 2 / (2 - ρ²),  ω_{k+1} = 1 / (1 - ρ² ω_k / 4),

which gives ``z_k = T_k(W/ρ) z_0 / T_k(1/ρ)`` (Golub & Varga 1961) for an estimate ``ρ`` of
the SLEM of ``W``. Every ω-combination has coefficients summing to 1 and ``W`` preserves the
average, so the average is kept exactly in both forms.

:func:`node_step` is the one computation a consensus node does per round; :func:`run_nodes`
calls it in a Python loop over the agents and is the reference for the distributed protocol.

>>> from deepteams.common.model.graphs import path
>>> from deepteams.consensus.weights import best_constant
>>> W = best_constant(path(3))
>>> plain(W, np.array([3.0, 0.0, 0.0]), 2)
array([1.5 , 0.75, 0.75])
>>> run_nodes(W, np.array([3.0, 0.0, 0.0]), 2)
array([1.5 , 0.75, 0.75])
"""

from __future__ import annotations

from collections.abc import Iterator
from itertools import count

import numpy as np

from deepteams.common.errors import ConfigError, DimensionError

from .analysis import slem

__all__ = [
    "ACCELERATIONS",
    "chebyshev",
    "chebyshev_omegas",
    "iterates",
    "node_step",
    "plain",
    "run_nodes",
]

ACCELERATIONS: tuple[str | None, ...] = (None, "chebyshev")
"""Values accepted for ``accel``."""


def _check(W: np.ndarray, z0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    M = np.asarray(W, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise DimensionError("W", "(n, n)", M.shape)
    z = np.asarray(z0, dtype=float)
    if z.ndim not in (1, 2) or z.shape[0] != M.shape[0]:
        raise DimensionError("z0", f"({M.shape[0]},) or ({M.shape[0]}, m)", z.shape)
    return M, z


def _check_rounds(K: int) -> int:
    if isinstance(K, bool) or not isinstance(K, int | np.integer) or K < 0:
        raise ConfigError("K", f"number of rounds must be an integer >= 0, found {K!r}")
    return int(K)


def _check_rho(rho: float) -> float:
    if not 0.0 <= rho < 1.0:
        raise ConfigError(
            "rho", f"SLEM estimate must be in [0, 1), found {rho!r}; use analysis.slem(W)"
        )
    return float(rho)


def _check_accel(accel: str | None) -> str | None:
    if accel not in ACCELERATIONS:
        raise ConfigError("accel", f"unknown acceleration {accel!r}; use None or 'chebyshev'")
    return accel


def _next_omega(k: int, rho: float, previous: float) -> float:
    """``ω_k`` from ``ω_{k-1}``: 1, then ``2/(2 - ρ²)``, then ``1/(1 - ρ² ω_{k-1}/4)``."""
    if k == 1:
        return 1.0
    return 2.0 / (2.0 - rho**2) if k == 2 else 1.0 / (1.0 - rho**2 * previous / 4.0)


def chebyshev_omegas(rho: float, K: int) -> np.ndarray:
    """Mixing factors ``[ω_1, ..., ω_K]``, shape (K,), for the SLEM estimate ``rho``.

    They decrease from ω_2 to the limit ``2 / (1 + sqrt(1 - ρ²))``.

    >>> chebyshev_omegas(0.5, 4)
    array([1.        , 1.14285714, 1.07692308, 1.07216495])
    """
    rho, K = _check_rho(rho), _check_rounds(K)
    omegas = np.ones(K)
    for k in range(2, K + 1):
        omegas[k - 1] = _next_omega(k, rho, omegas[k - 2])
    return omegas


def plain(W: np.ndarray, z0: np.ndarray, K: int) -> np.ndarray:
    """``W^K z0`` by K matrix products; z0 and the result have shape (n,) or (n, m)."""
    M, z = _check(W, z0)
    for _ in range(_check_rounds(K)):
        z = M @ z
    return z


def chebyshev(W: np.ndarray, z0: np.ndarray, K: int, rho: float | None = None) -> np.ndarray:
    """K Chebyshev-accelerated rounds from z0, (n,) or (n, m); ``rho`` defaults to the SLEM.

    The error after K rounds is at most ``1 / T_K(1/ρ)`` times the initial one when
    ``rho`` is at least the true SLEM (see :func:`deepteams.consensus.analysis.predicted_error`).
    """
    M, z = _check(W, z0)
    omegas = chebyshev_omegas(slem(M) if rho is None else rho, _check_rounds(K))
    previous = z
    for omega in omegas:
        z, previous = omega * (M @ z) + (1.0 - omega) * previous, z
    return z


def iterates(
    W: np.ndarray, z0: np.ndarray, accel: str | None = None, rho: float | None = None
) -> Iterator[np.ndarray]:
    """Endless iterator over ``z_0, z_1, ...`` (each like z0) of the plain or Chebyshev rounds.

    >>> from itertools import islice
    >>> W = np.array([[0.5, 0.5], [0.5, 0.5]])
    >>> [z.tolist() for z in islice(iterates(W, np.array([1.0, 0.0])), 2)]
    [[1.0, 0.0], [0.5, 0.5]]
    """
    M, z = _check(W, z0)
    accelerate = _check_accel(accel) == "chebyshev"
    rho = _check_rho(slem(M) if rho is None else rho) if accelerate else 0.0
    previous, omega = z, 1.0
    yield z
    for k in count(1):
        if accelerate:
            omega = _next_omega(k, rho, omega)
        z, previous = omega * (M @ z) + (1.0 - omega) * previous, z
        yield z


def node_step(
    w_ii: float,
    own: np.ndarray,
    neighbor_weights: np.ndarray,
    neighbor_values: np.ndarray,
    prev_own: np.ndarray | None = None,
    omega: float = 1.0,
) -> np.ndarray:
    """One agent's round: ``ω (w_ii own + Σ_j w_ij v_j) + (1 - ω) prev_own``, shape (m,).

    ``own`` and ``prev_own`` (this agent's value one round earlier) have shape (m,),
    ``neighbor_weights`` shape (d,) and ``neighbor_values`` shape (d, m), in the same
    neighbour order. ``prev_own`` may be omitted when ``omega == 1`` (plain rounds and the
    first Chebyshev round).

    >>> node_step(0.5, np.array([2.0]), np.array([0.25, 0.25]), np.array([[0.0], [4.0]]))
    array([2.])
    """
    x = np.asarray(own, dtype=float)
    weights = np.asarray(neighbor_weights, dtype=float)
    values = np.asarray(neighbor_values, dtype=float).reshape((weights.size, *x.shape))
    mixed = w_ii * x + np.tensordot(weights, values, axes=1)
    if omega == 1.0:
        return mixed
    if prev_own is None:
        raise ConfigError("prev_own", f"needed when omega = {omega} != 1 (Chebyshev rounds)")
    return omega * mixed + (1.0 - omega) * np.asarray(prev_own, dtype=float)


def run_nodes(
    W: np.ndarray,
    z0: np.ndarray,
    K: int,
    accel: str | None = None,
    rho: float | None = None,
) -> np.ndarray:
    """K rounds of the per-node form, a Python loop over agents; result shaped like z0.

    Agent ``i`` reads ``W[i, i]`` and the nonzero ``W[i, j]`` of its row, receives the
    neighbours' values of the previous round and calls :func:`node_step`; round ``k``
    (1-based) uses ``ω_k = chebyshev_omegas(rho, K)[k - 1]`` and the agent's own value of
    round ``k - 2``. Agrees with :func:`plain` / :func:`chebyshev` to rounding.
    """
    M, z = _check(W, z0)
    K = _check_rounds(K)
    if _check_accel(accel) == "chebyshev":
        omegas = chebyshev_omegas(slem(M) if rho is None else rho, K)
    else:
        omegas = np.ones(K)
    vector = z.ndim == 1
    values = z.reshape(z.shape[0], -1)
    n = M.shape[0]
    rows = [[j for j in np.flatnonzero(M[i]) if j != i] for i in range(n)]
    previous = values
    for omega in omegas:
        new = np.empty_like(values)
        for i, nbrs in enumerate(rows):
            new[i] = node_step(M[i, i], values[i], M[i, nbrs], values[nbrs], previous[i], omega)
        previous, values = values, new
    return values[:, 0] if vector else values
