"""Seeded random scenarios for tests and benchmarks (as scenario tables, validated on load)."""

from __future__ import annotations

from typing import Any

import numpy as np

from deepteams.common.model.scenario import Scenario, from_dict

__all__ = ["random_tables", "random_scenario"]


def _spd(rng: np.random.Generator, d: int, lo: float = 0.5) -> list[list[float]]:
    M = rng.standard_normal((d, d))
    return (M @ M.T / d + lo * np.eye(d)).tolist()


def random_tables(rng: np.random.Generator, *, n: int = 6, T: int = 12, d_x: int = 2,
                  d_u: int = 2, mu_one: bool = False, references: bool = True,
                  constrained: str | None = None, lam: float = 0.5, H: int = 5,
                  noise_std: float = 0.0, recursively_feasible: bool = False) -> dict[str, Any]:
    """Tables of a random scenario.

    ``constrained``: None (Problem 1), "theorem2" (alpha in (0, 1], alpha <= gamma) or
    "theorem3" (alpha in [-1, 1], |alpha| <= gamma, symmetric boxes).
    ``mu_one``: gamma_i = alpha_i with alphabar = 1, hence mu = 1.
    ``recursively_feasible``: a contraction A, B = I and actions larger than the state boxes,
    so every local and global QP stays feasible (the setting in which Theorems 2 and 3 speak).
    """
    A = (np.eye(d_x) + 0.2 * rng.standard_normal((d_x, d_x))).tolist()
    B = rng.standard_normal((d_x, d_u)).tolist()
    if recursively_feasible:
        d_u = d_x
        Qo, _ = np.linalg.qr(rng.standard_normal((d_x, d_x)))
        A = (rng.uniform(0.3, 0.95) * Qo).tolist()
        B = np.eye(d_x).tolist()
    if constrained == "theorem3":
        alpha = rng.uniform(-1.0, 1.0, n)
        alpha[np.abs(alpha) < 0.05] = 0.5
        gamma = np.abs(alpha) + rng.uniform(0.0, 1.0, n)
    else:
        alpha = rng.uniform(0.2, 1.0, n)
        if mu_one:
            alpha = alpha / alpha.mean()
            gamma = alpha.copy()
        else:
            gamma = alpha + rng.uniform(0.1, 1.5, n)
    tables: dict[str, Any] = {
        "name": "random",
        "seed": int(rng.integers(1 << 30)),
        "team": {"n": n, "T": T},
        "dynamics": {"A": A, "B": B, "noise_std": noise_std},
        "cost": {
            "Q": _spd(rng, d_x, 0.1), "R": _spd(rng, d_u, 0.5),
            "Qbar": _spd(rng, d_x, 0.1), "Rbar": _spd(rng, d_u, 0.1),
            "s": rng.uniform(-2, 2, (T, d_x)).tolist(),
        },
        "agents": {"alpha": alpha.tolist(), "gamma": gamma.tolist()},
    }
    if constrained is None:
        tables["agents"]["x0"] = rng.uniform(-1, 1, (n, d_x)).tolist()
    else:
        # Boxes around the origin; initial states well inside them.
        xb = rng.uniform(1.0, 3.0, d_x)
        ub = rng.uniform(0.05, 0.5, d_u) if not recursively_feasible else 40 * xb.max() * np.ones(d_u)
        if constrained == "theorem3":
            xlo, xhi, ulo, uhi = -xb, xb, -ub, ub
        else:
            xlo = -xb * rng.uniform(0.5, 1.5, d_x)
            xhi = xb
            ulo = -ub * rng.uniform(0.5, 1.5, d_u)
            uhi = ub
        tables["constraints"] = {
            "x_min": xlo.tolist(), "x_max": xhi.tolist(), "u_min": ulo.tolist(),
            "u_max": uhi.tolist(), "xbar_min": (1.2 * xlo).tolist(),
            "xbar_max": (1.2 * xhi).tolist(), "ubar_min": (1.5 * ulo).tolist(),
            "ubar_max": (1.5 * uhi).tolist(),
        }
        tables["agents"]["x0"] = (rng.uniform(0.1, 0.6, (n, d_x)) * rng.choice(
            [-1, 1], (n, d_x)) * np.minimum(-xlo, xhi)).tolist()
        tables["rhc"] = {"H": H, "lambda": lam, "bounds": constrained}
    if references:
        tables["agents"]["r"] = rng.uniform(-1, 1, (n, d_x)).tolist()
    if recursively_feasible and constrained is not None:
        # References beyond the boxes, so that the state constraints bind.
        tables["agents"]["r"] = (rng.uniform(-2, 2, (n, d_x)) * xb).tolist()
        tables["cost"]["s"] = (rng.uniform(-2, 2, (T, d_x)) * xb).tolist()
    return tables


def random_scenario(seed: int, **kwargs: Any) -> Scenario:
    return from_dict(random_tables(np.random.default_rng(seed), **kwargs), name=f"random-{seed}")
