"""The gauge transformation of Section 3A, in its exact form and in the paper's form.

Write kappa_i for the coefficient of the deep state in agent i's coordinates,
x_i = dx_i + kappa_i xbar. The paper takes kappa_i = alpha_i / gamma_i (eq. gauge). Then
(1/n) sum_i alpha_i dx_i = (1 - mu) xbar, so the deviations are not free of the deep state
unless mu = 1, and Theorem 1 is exactly optimal only at mu = 1.

The exact gauge takes kappa_i = alpha_i / (gamma_i mu). Then (1/n) sum_i alpha_i dx_i = 0:
the deviations are orthogonal to the deep state in the gamma-weighted inner product
<a, b> = (1/n) sum_i gamma_i a_i' b_i, the cross terms of the cost vanish, and

    (1/n) sum gamma_i |x_i - r_i|_Q = (1/n) sum gamma_i |dx_i - dr_i|_Q + (1/mu) |xbar - rbar|_Q

(likewise for u). The global problem weighs Q/mu + Qbar and R/mu + Rbar instead of the
paper's (2 - mu) Q + Qbar and (2 - mu) R + Rbar. The local optimal laws are linear in
(dx_i, dr_i), so they keep (1/n) sum alpha_i dx_i = 0 along the trajectory: the n + 1 problems
are exactly the team problem. Both forms coincide when mu = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.errors import ConfigError

__all__ = ["METHODS", "Gauge", "make_gauge", "deep", "public_quantities"]

METHODS = ("decomposed", "paper")


def deep(values: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Deep state (1/n) sum_i alpha_i v_i of ``values`` (n, d) -> (d,).

    Summed as contributions alpha_i v_i in agent order, exactly as the cloud server does, so
    that the in-process and the distributed runs agree to the last bit.
    """
    contributions = alpha[:, None] * values
    return contributions.sum(axis=0) / values.shape[0]


def public_quantities(alpha: np.ndarray, gamma: np.ndarray,
                      r: np.ndarray) -> tuple[float, float, np.ndarray, float]:
    """(mu, alphabar, rbar, kappa_max) from the registrations: the run's public parameters.

    kappa_max = max_i |alpha_i| / (gamma_i mu), in the exact gauge.
    """
    n = alpha.size
    mu = float(np.sum(alpha * alpha / gamma) / n)
    alpha_bar = float(np.sum(alpha) / n)
    kappa_max = float(np.max(np.abs(alpha) / gamma) / mu) if mu > 0 else float("inf")
    return mu, alpha_bar, deep(r, alpha), kappa_max


@dataclass(frozen=True)
class Gauge:
    """Coordinates of the decomposition. ``kappa`` has shape (n,) (or a scalar for one agent)."""

    method: str
    mu: float
    alpha_bar: float
    r_bar: np.ndarray  # (d_x,)
    weight: float  # factor on Q and R in the global problem: 1/mu or 2 - mu

    def kappa(self, alpha: np.ndarray | float, gamma: np.ndarray | float) -> np.ndarray:
        k = np.asarray(alpha, dtype=float) / np.asarray(gamma, dtype=float)
        return k / self.mu if self.method == "decomposed" else k

    @property
    def deep_gain(self) -> float:
        """(1/n) sum_i alpha_i kappa_i: the share of the global action in the deep action."""
        return 1.0 if self.method == "decomposed" else self.mu

    def global_weights(self, Q: np.ndarray, R: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray):
        """(Qg, Rg) of the global problem: bold Q and bold R."""
        return self.weight * Q + Qbar, self.weight * R + Rbar

    def global_linear(self, Q: np.ndarray, qbar: np.ndarray) -> np.ndarray:
        """q_t with cost |y|_Qg - 2 q_t' y for the global problem, shape (T, d_x).

        ``qbar`` (T, d_x) is the scenario's linear term of the deep-state cost (Qbar s_t).
        """
        return (self.weight * (Q @ self.r_bar))[None, :] + qbar


def make_gauge(method: str, mu: float, alpha_bar: float, r_bar: np.ndarray) -> Gauge:
    if method not in METHODS:
        raise ConfigError("method", f"expected one of {', '.join(METHODS)}, found {method!r}")
    if mu <= 0:
        raise ConfigError("agents.alpha", "mu = (1/n) sum alpha_i^2 / gamma_i must be > 0")
    weight = 1.0 / mu if method == "decomposed" else 2.0 - mu
    return Gauge(method=method, mu=mu, alpha_bar=alpha_bar, r_bar=np.asarray(r_bar, float), weight=weight)
