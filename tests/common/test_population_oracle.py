"""The centralized receding horizon of sub-populations (common/control/centralized.py with groups,
``solve --method centralized`` on a ``[[populations]]`` scenario): the oracle of their gap,
checked against the joint LQ where no box binds and against scipy's own solver where boxes bind."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.optimize import LinearConstraint, minimize

from deepteams.common.model.generate import random_tables
from deepteams.common.model.population_laws import centralized_rhc, simulate_populations
from deepteams.common.model.populations import parse_populations
from deepteams.common.model.scenario import from_dict, load


def _populated(seed: int, S: int, n: int = 5, T: int = 8, H: int = 4, theorem: str = "theorem3",
               constrained: bool = True) -> dict[str, Any]:
    """Stable plants B = I per population, own Q and R; binding state boxes (references outside)."""
    rng = np.random.default_rng(seed)
    t = random_tables(rng, n=n, T=T, H=H, constrained=theorem if constrained else None,
                      recursively_feasible=True)
    d = len(t["dynamics"]["A"])
    sizes = np.full(S, n // S)
    sizes[-1] += n - sizes.sum()
    pops = []
    for s in range(S):
        q, _ = np.linalg.qr(rng.standard_normal((d, d)))
        M, N = rng.standard_normal((d, d)), rng.standard_normal((d, d))
        pops.append({"name": f"g{s}", "A": (rng.uniform(0.4, 0.9) * q).tolist(),
                     "B": np.eye(d).tolist(), "Q": (M @ M.T / d + 0.2 * np.eye(d)).tolist(),
                     "R": (N @ N.T / d + 0.5 * np.eye(d)).tolist(),
                     **({"agents": int(sizes[s])} if s < S - 1 else {})})
    t["populations"] = pops
    if constrained:
        t["rhc"] = {"H": H, "bounds": "announced", "lambda": 0.1}
    return t


@pytest.mark.parametrize("S", [1, 2, 3])
def test_with_loose_boxes_and_the_whole_horizon_it_is_the_joint_lq(S: int) -> None:
    """Boxes that never bind and H = T - 1: the receding horizon is the finite-horizon LQ optimum
    (Remark after Theorem 3), the joint Riccati oracle of Problem 1."""
    t = _populated(3, S, T=7, H=6)
    for key in t["constraints"]:
        t["constraints"][key] = [1e3 * np.sign(v) for v in t["constraints"][key]]
    rhc = simulate_populations(from_dict(t), "centralized")
    del t["constraints"], t["rhc"]
    lq = simulate_populations(from_dict(t), "centralized")
    assert rhc.cost == pytest.approx(lq.cost, rel=1e-7)
    np.testing.assert_allclose(rhc.u, lq.u, atol=1e-5)


def _scipy_first_action(sc, model, x0: np.ndarray, k: int, h: int) -> tuple[np.ndarray, float]:
    """Problem 2's horizon-h problem at step k written here from the paper's cost
    (eq. per_step_cost with each agent's own Q_s, R_s) over the stacked actions, hard boxes,
    solved by SLSQP: (first joint action (n, d_u), optimal value)."""
    n, d_x, d_u = sc.n, sc.d_x, sc.d_u
    c = sc.constraints
    A = [model.pops[s].A for s in model.of]
    B = [model.pops[s].B for s in model.of]
    Q = [model.pops[s].Q for s in model.of]
    R = [model.pops[s].R for s in model.of]
    g, a = model.gamma, model.alpha
    s_win = sc.s[k + 1:k + 1 + h]
    Qb = sc.Qbar if sc.Qbar_input is None else sc.Qbar_input

    def states(U: np.ndarray) -> np.ndarray:
        U = U.reshape(h, n, d_u)
        X = np.empty((h, n, d_x))
        x = x0
        for tau in range(h):
            x = np.stack([A[i] @ x[i] + B[i] @ U[tau, i] for i in range(n)])
            X[tau] = x
        return X

    def cost(Uf: np.ndarray) -> float:
        U, X = Uf.reshape(h, n, d_u), states(Uf)
        total = 0.0
        for tau in range(h):
            for i in range(n):
                e = X[tau, i] - sc.r[i]
                total += g[i] * (e @ Q[i] @ e + U[tau, i] @ R[i] @ U[tau, i]) / n
            xb, ub = a @ X[tau] / n, a @ U[tau] / n
            e = xb - s_win[tau]
            total += e @ Qb @ e + xb @ (sc.Qbar - Qb) @ xb + ub @ sc.Rbar @ ub
        return float(total)

    # States are affine in U: their rows, for linear constraints.
    m = h * n * d_u
    X0 = states(np.zeros(m)).reshape(h, -1)
    cols = np.stack([states(e).reshape(h, -1) - X0 for e in np.eye(m)], axis=-1)  # (h, n d_x, m)
    rows, lo, hi = [np.eye(m)], [np.tile(c.u_min, h * n)], [np.tile(c.u_max, h * n)]
    Cu = np.kron(a[None, :] / n, np.eye(d_u))
    rows.append(np.kron(np.eye(h), Cu))
    lo.append(np.tile(c.ubar_min, h))
    hi.append(np.tile(c.ubar_max, h))
    Cx = np.kron(a[None, :] / n, np.eye(d_x))
    for tau in range(h):
        rows += [cols[tau], Cx @ cols[tau]]
        lo += [np.tile(c.x_min, n) - X0[tau], c.xbar_min - Cx @ X0[tau]]
        hi += [np.tile(c.x_max, n) - X0[tau], c.xbar_max - Cx @ X0[tau]]
    lin = LinearConstraint(np.vstack(rows), np.concatenate(lo), np.concatenate(hi))
    res = minimize(cost, np.zeros(m), method="SLSQP", constraints=[lin],
                   options={"ftol": 1e-13, "maxiter": 500})
    assert res.success, res.message
    return res.x.reshape(h, n, d_u)[0], float(res.fun)


@pytest.mark.parametrize("seed,S", [(1, 2), (2, 3), (4, 2)])
def test_the_first_action_is_the_one_scipy_finds(seed: int, S: int) -> None:
    """Where the boxes bind, the joint QP's first action against an independent formulation
    solved by another solver (no gauge, no shared code but the scenario)."""
    sc = from_dict(_populated(seed, S, n=4))
    model = parse_populations(sc)
    ctrl = centralized_rhc(sc, model)
    u0 = ctrl.team_action(0, sc.x0)
    assert ctrl.last_slack <= 1e-7
    want, _ = _scipy_first_action(sc, model, sc.x0, 0, min(sc.rhc.H, sc.T - 1))
    np.testing.assert_allclose(u0, want, atol=2e-4 * max(1.0, float(np.abs(want).max())))
    c = sc.constraints
    assert (u0 >= c.u_min - 1e-9).all() and (u0 <= c.u_max + 1e-9).all()


def test_a_binding_case_is_binding() -> None:
    """The scipy comparison is about constrained optima: the unconstrained optimum leaves a box."""
    t = _populated(1, 2, n=4)
    sc = from_dict(t)
    res = simulate_populations(sc, "centralized")
    del t["constraints"], t["rhc"]
    free = simulate_populations(from_dict(t), "centralized")
    c = sc.constraints
    assert ((free.x > c.x_max) | (free.x < c.x_min)).any()
    assert res.max_violation <= 1e-9 and res.cost > free.cost


def test_solve_centralized_runs_on_the_built_in() -> None:
    sc = load("leader-follower-constrained", overrides={"team.n": 6, "team.T": 12})
    cen = simulate_populations(sc, "centralized")
    dec = simulate_populations(sc)
    assert cen.max_violation <= 1e-9 and cen.max_slack <= 1e-7
    assert cen.cost <= dec.cost * (1 + 1e-9)  # the oracle is at least as good as the split
