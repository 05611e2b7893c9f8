"""Convergence rates of consensus rounds, predicted from the weight matrix alone.

For a doubly stochastic ``W`` (n, n) the error ``e_k = z_k - 11ᵀz_0/n`` of the plain rounds
obeys ``‖e_K‖ <= ρ^K ‖e_0‖`` with ``ρ = ‖W - 11ᵀ/n‖₂`` (the SLEM when ``W`` is symmetric).
Chebyshev rounds tuned to ``ρ`` obey ``‖e_K‖ <= ‖e_0‖ / T_K(1/ρ) = 2 r^K / (1 + r^{2K}) ‖e_0‖``
with ``r = (1 - sqrt(1 - ρ²)) / ρ``, so they need about ``sqrt`` as many rounds.
Norms are Euclidean (Frobenius for values of shape (n, m)).

>>> from deepteams.common.model.graphs import path
>>> from deepteams.consensus.weights import best_constant
>>> W = best_constant(path(3))
>>> round(slem(W), 6)
0.5
>>> predicted_rounds(W, 1e-6), predicted_rounds(W, 1e-6, accel="chebyshev")
(20, 12)
"""

from __future__ import annotations

import math

import numpy as np

from deepteams.common.errors import ConfigError, DimensionError, GraphError

__all__ = ["predicted_error", "predicted_rounds", "slem", "spectral_gap"]


def slem(W: np.ndarray) -> float:
    """Second largest eigenvalue modulus ``‖W - 11ᵀ/n‖₂`` of a doubly stochastic W (n, n).

    For a non-symmetric W this is the spectral norm, the per-round contraction factor.

    >>> slem(np.array([[0.75, 0.25], [0.25, 0.75]]))
    0.5
    """
    M = np.asarray(W, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise DimensionError("W", "(n, n)", M.shape)
    D = M - 1.0 / M.shape[0]
    if np.allclose(M, M.T, rtol=0.0, atol=1e-14):
        return float(np.max(np.abs(np.linalg.eigvalsh((D + D.T) / 2))))
    return float(np.linalg.norm(D, 2))


def spectral_gap(W: np.ndarray) -> float:
    """``1 - slem(W)``: positive exactly when the rounds converge to the average."""
    return 1.0 - slem(W)


def _rho(rho: float | None, s: float) -> float:
    if rho is None:
        return s
    if not 0.0 <= rho < 1.0:
        raise ConfigError("rho", f"SLEM estimate must be in [0, 1), found {rho!r}")
    return float(rho)


def _chebyshev_bound(s: float, rho: float, K: int) -> float:
    """``max_{|x| <= s} |T_K(x/ρ)| / T_K(1/ρ)``, evaluated without overflow."""
    if rho == 0.0:
        return s**K  # all ω are 1: plain rounds
    b = math.acosh(1.0 / rho)
    if s <= rho:
        r = math.exp(-b)  # = (1 - sqrt(1 - ρ²)) / ρ
        return 2.0 * r**K / (1.0 + r ** (2 * K))
    a = math.acosh(s / rho)  # the estimate is too small: |T_K| grows on (ρ, s]
    return math.exp(K * (a - b)) * (1.0 + math.exp(-2 * K * a)) / (1.0 + math.exp(-2 * K * b))


def _bound(s: float, K: int, accel: str | None, rho: float) -> float:
    """Error factor after K rounds for SLEM ``s`` (Chebyshev tuned to ``rho``)."""
    if K == 0:
        return 1.0
    try:
        return s**K if accel is None else _chebyshev_bound(s, rho, K)
    except OverflowError:  # only for a W that does not converge (s > 1)
        return math.inf


def predicted_error(
    W: np.ndarray, K: int, accel: str | None = None, rho: float | None = None
) -> float:
    """Bound on ``‖z_K - avg‖ / ‖z_0 - avg‖`` after K rounds of plain or Chebyshev rounds.

    ``rho`` is the SLEM estimate the Chebyshev rounds were tuned with (default: the SLEM);
    the bound stays valid when it is wrong. Assumes a symmetric W for Chebyshev rounds.

    >>> W = np.array([[0.75, 0.25], [0.25, 0.75]])
    >>> predicted_error(W, 3), round(predicted_error(W, 3, accel="chebyshev"), 6)
    (0.125, 0.038462)
    """
    if isinstance(K, bool) or not isinstance(K, int | np.integer) or K < 0:
        raise ConfigError("K", f"number of rounds must be an integer >= 0, found {K!r}")
    if accel not in (None, "chebyshev"):
        raise ConfigError("accel", f"unknown acceleration {accel!r}; use None or 'chebyshev'")
    s = slem(W)
    return _bound(s, int(K), accel, _rho(rho, s))


def predicted_rounds(
    W: np.ndarray, tol: float, accel: str | None = None, rho: float | None = None
) -> int:
    """Fewest rounds K with ``predicted_error(W, K, accel, rho) <= tol``.

    Plain rounds: ``ceil(log(tol) / log(ρ))``. Chebyshev rounds: the smallest K with
    ``2 r^K / (1 + r^{2K}) <= tol``, i.e. ``r^K <= tol / (1 + sqrt(1 - tol²))``.
    """
    if not tol > 0.0:
        raise ConfigError("tol", f"tolerance must be positive, found {tol!r}")
    if accel not in (None, "chebyshev"):
        raise ConfigError("accel", f"unknown acceleration {accel!r}; use None or 'chebyshev'")
    s = slem(W)
    if s >= 1.0:
        raise GraphError(
            f"consensus rounds do not converge: SLEM = {s:.6g} >= 1; the graph is disconnected "
            "or the weights are not a consensus design (use weights.design)"
        )
    if tol >= 1.0:
        return 0
    rho = _rho(rho, s)
    if s == 0.0 or rho == 0.0:
        K = 1 if s == 0.0 else math.ceil(math.log(tol) / math.log(s))
    elif accel is None:
        K = math.ceil(math.log(tol) / math.log(s))
    elif s <= rho:
        r = (1.0 - math.sqrt(1.0 - rho**2)) / rho
        # rho ~ 1e-16 (a complete graph) rounds r to 0: one round is then exact.
        K = 1 if r <= 0.0 else math.ceil(math.log(tol / (1.0 + math.sqrt(1.0 - tol**2))) / math.log(r))
    else:  # the bound decreases in K: double, then bisect
        lo, hi = 0, 1
        while _bound(s, hi, accel, rho) > tol:
            lo, hi = hi, 2 * hi
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if _bound(s, mid, accel, rho) > tol else (lo, mid)
        K = hi
    # guard the closed forms against rounding at the boundary
    while _bound(s, K, accel, rho) > tol:
        K += 1
    while K > 0 and _bound(s, K - 1, accel, rho) <= tol:
        K -= 1
    return K
