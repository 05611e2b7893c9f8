"""Team cost J_n (eq. total_cost) and constraint violations of Problem 2, from trajectories.

Trajectories: x (T, n, d_x) with x[0] = x_1 = x0, u (T, n, d_u) with u[T-1] = u_T = 0.
These are the base model's; every team structure has its own ``cost`` and ``violation``
(deepteams.common.structures), which is what callers should use for any scenario.
"""

from __future__ import annotations

import numpy as np

from deepteams.common.control.gauge import deep
from deepteams.common.model.scenario import Scenario

__all__ = ["quad", "team_cost", "team_cost_as_written", "step_costs", "stage_cost", "max_violation"]


def quad(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """|v|_M = v' M v over the last axis."""
    return np.einsum("...i,ij,...j->...", v, M, v)


def _deep_series(values: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return np.stack([deep(v, alpha) for v in values])


def step_costs(sc: Scenario, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(1/n) sum_i c^i_t for t = 1..T, shape (T,), in the standard form.

    Each step is charged with the factors in force at that step (time-varying attacks).
    """
    if len(sc.phase_starts) > 1:
        return np.concatenate([
            _step_costs(scp, x[a:b], u[a:b], sc.s[a:b], sc.qbar[a:b]) for a, b, scp in sc.segments()
        ])
    return _step_costs(sc, x, u, sc.s, sc.qbar)


def stage_cost(sc: Scenario, k: int, x: np.ndarray, u: np.ndarray,
               phases: list[Scenario] | None = None) -> float:
    """(1/n) sum_i c^i_t of step k alone (its entry of :func:`step_costs`): x (n, d_x) and
    u (n, d_u) that step's, charged with the factors of the phase in force at k. ``phases``:
    ``[sc.for_phase(p) ...]`` made once by a caller that asks step after step."""
    p = sc.phase_index(k)
    scp = phases[p] if phases is not None else sc.for_phase(p)
    return float(_step_costs(scp, x[None], u[None], sc.s[k:k + 1], sc.qbar[k:k + 1])[0])


def _step_costs(sc: Scenario, x: np.ndarray, u: np.ndarray, s: np.ndarray,
                qbar: np.ndarray) -> np.ndarray:
    n = sc.n
    xbar = _deep_series(x, sc.alpha)
    ubar = _deep_series(u, sc.alpha)
    local = (sc.gamma[None, :] * (quad(x - sc.r[None], sc.Q) + quad(u, sc.R))).sum(axis=1) / n
    Qbar_in = sc.Qbar if sc.Qbar_input is None else sc.Qbar_input
    glob = quad(xbar, sc.Qbar) - 2.0 * np.einsum("ti,ti->t", qbar, xbar) + quad(s, Qbar_in)
    return local + glob + quad(ubar, sc.Rbar)


def team_cost(sc: Scenario, x: np.ndarray, u: np.ndarray) -> float:
    """J_n = (1/n) sum_{t=1}^T sum_i c^i_t of the base model."""
    return float(step_costs(sc, x, u).sum())


def team_cost_as_written(sc: Scenario, x: np.ndarray, u: np.ndarray) -> float:
    """J_n in the form the file wrote (Example 1's |x_i - xbar|_Q form when so declared)."""
    if sc.local_reference != "deep_state":
        return team_cost(sc, x, u)
    if len(sc.phase_starts) > 1:
        return float(sum(team_cost_as_written(scp.replace(s=sc.s[a:b], qbar=sc.qbar[a:b]), x[a:b],
                                              u[a:b]) for a, b, scp in sc.segments()))
    xbar = _deep_series(x, sc.alpha)
    ubar = _deep_series(u, sc.alpha)
    dev = x - xbar[:, None, :]
    local = (sc.gamma[None, :] * (quad(dev, sc.Q) + quad(u, sc.R))).sum(axis=1) / sc.n
    return float((local + quad(xbar - sc.s, sc.Qbar_input) + quad(ubar, sc.Rbar)).sum())


def max_violation(sc: Scenario, x: np.ndarray, u: np.ndarray) -> float:
    """Largest violation of any constraint of Problem 2 over agents and times; 0.0 if none."""
    c = sc.constraints
    if c is None:
        return 0.0
    alphas = [scp.alpha for a, b, scp in sc.segments() for _ in range(a, b)]
    xbar = np.stack([deep(x[k], alphas[k]) for k in range(x.shape[0])])
    ubar = np.stack([deep(u[k], alphas[k]) for k in range(u.shape[0] - 1)])  # u_T = 0: no decision
    parts = [
        x - c.x_max, c.x_min - x, u[:-1] - c.u_max, c.u_min - u[:-1],
        xbar - c.xbar_max, c.xbar_min - xbar, ubar - c.ubar_max, c.ubar_min - ubar,
    ]
    worst = max(float(np.max(p, initial=-np.inf)) for p in parts)
    return max(worst, 0.0)
