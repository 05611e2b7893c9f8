"""The receding horizon at H < T - 1 against an oracle that shares no code with the controllers.

The oracle is Problem 2 with its (here inactive) constraints dropped, solved at every step as
the paper's open-loop problem over the next h = min(H, T - t) steps (t = k + 1 the 1-based time:
actions u_t..u_{t+h-1}, states x_{t+1}..x_{t+h}, u_T = 0), over the JOINT state of all agents,
as one dense KKT system in numpy: the cost as the scenario file writes it
(``(1/n) sum_i gamma_i (|x_i - xbar|_Q + |u_i|_R) + |xbar - s_t|_Qbar``) and the dynamics as
equalities. No gauge, no Riccati, no condensed template, no piqp. With the boxes inactive the
decomposed RHC (local + global, Theorems 2-3) and the centralized RHC must both follow it.

The horizon's length is also asserted directly, from a table written out by hand.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.common.control.controller import GlobalPolicy, boxes_for, make_gauge_for
from deepteams.common.control.rhc import RecedingHorizon
from deepteams.common.model.scenario import load_text
from deepteams.common.simulate import simulate
from deepteams.common.structures.base import public_of

N, T, H = 5, 12, 3

# Heterogeneous factors, a coupled plant that is not the identity, boxes far from binding.
SCENARIO = f"""
name = "horizon-oracle"
seed = 4

[team]
n = {N}
T = {T}

[dynamics]
A = [[1.0, 0.2], [-0.1, 0.9]]
B = [[0.5, 0.0], [0.1, 1.0]]

[cost]
local_reference = "deep_state"
Q = [[5.0, 0.0], [0.0, 2.0]]
R = [[3.0, 0.5], [0.5, 2.0]]
Qbar = [[1.0, 0.0], [0.0, 1.5]]
s = [2.0, -1.0]

[agents]
alpha = [1.0, 0.6, 0.8, 0.5, 0.9]
gamma = "alpha"
x0 = {{ uniform = [[-1.0, -1.0], [1.0, 1.0]] }}

[constraints]
u_min = [-500.0, -500.0]
u_max = [500.0, 500.0]

[rhc]
H = {H}
lambda = 0.5
bounds = "theorem2"
"""

# h at 0-based step k = 0..T-1 for T = 12, H = 3, written out: H actions while they fit before
# T, then 2, 1, and none at the last step.
HORIZONS = [3, 3, 3, 3, 3, 3, 3, 3, 3, 2, 1, 0]


def _scenario():
    return load_text(SCENARIO)


def _joint_weights(sc):
    """(Mx, Mu, C): per-step cost X' Mx X + U' Mu U - 2 (C' Qbar s_t)' X (+ const), from the
    file's cost. X = (x_1..x_n) stacked (n d_x,), C: X -> xbar."""
    alpha, gamma, n = sc.alpha, sc.gamma, sc.n
    Q, R = sc.Q, sc.R
    Qbar = sc.Qbar if sc.Qbar_input is None else sc.Qbar_input
    d_x, d_u = sc.d_x, sc.d_u
    C = np.zeros((d_x, n * d_x))
    for i in range(n):
        C[:, i * d_x:(i + 1) * d_x] = alpha[i] / n * np.eye(d_x)
    Mx = C.T @ Qbar @ C
    Mu = np.zeros((n * d_u, n * d_u))
    for i in range(n):
        Di = -C.copy()
        Di[:, i * d_x:(i + 1) * d_x] += np.eye(d_x)  # X -> x_i - xbar
        Mx += gamma[i] / n * Di.T @ Q @ Di
        Mu[i * d_u:(i + 1) * d_u, i * d_u:(i + 1) * d_u] = gamma[i] / n * R
    return Mx, Mu, C, Qbar


def _open_loop(sc, X0: np.ndarray, t: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(U (h, n d_u), X (h, n d_x)): the joint horizon-h problem from X0 at 1-based time t, by
    its KKT system over z = (X_{t+1}..X_{t+h}, U_t..U_{t+h-1}) and the dynamics multipliers."""
    Mx, Mu, C, Qbar = _joint_weights(sc)
    n = sc.n
    nx, nu = n * sc.d_x, n * sc.d_u
    Aj = np.kron(np.eye(n), sc.A)
    Bj = np.kron(np.eye(n), sc.B)
    nz = h * (nx + nu)
    Hs = np.zeros((nz, nz))
    g = np.zeros(nz)
    E = np.zeros((h * nx, nz))
    e = np.zeros(h * nx)
    for tau in range(h):
        xs = slice(tau * nx, (tau + 1) * nx)  # X_{t+tau+1}
        us = slice(h * nx + tau * nu, h * nx + (tau + 1) * nu)  # U_{t+tau}
        Hs[xs, xs] = 2 * Mx
        Hs[us, us] = 2 * Mu
        g[xs] = -2 * C.T @ Qbar @ sc.s[t + tau]  # s at time t + tau + 1, index t + tau
        # X_{t+tau+1} - Aj X_{t+tau} - Bj U_{t+tau} = 0
        E[xs, xs] = np.eye(nx)
        E[xs, us] = -Bj
        if tau == 0:
            e[xs] = Aj @ X0
        else:
            E[xs, slice((tau - 1) * nx, tau * nx)] = -Aj
    K = np.block([[Hs, E.T], [E, np.zeros((h * nx, h * nx))]])
    z = np.linalg.solve(K, np.concatenate([-g, e]))
    return z[h * nx:nz].reshape(h, nu), z[:h * nx].reshape(h, nx)


def _oracle_run(sc, H: int = H) -> tuple[np.ndarray, np.ndarray]:
    """(x (T, n, d_x), u (T, n, d_u)) of the joint receding-horizon loop at horizon H."""
    n, d_x, d_u = sc.n, sc.d_x, sc.d_u
    x = np.zeros((T, n, d_x))
    u = np.zeros((T, n, d_u))
    x[0] = sc.x0
    for k in range(T):
        t = k + 1
        h = min(H, T - t)
        if h > 0:
            U, _ = _open_loop(sc, x[k].reshape(-1), t, h)
            u[k] = U[0].reshape(n, d_u)
        if k < T - 1:
            x[k + 1] = x[k] @ sc.A.T + u[k] @ sc.B.T
    return x, u


@pytest.fixture(scope="module")
def oracle():
    sc = _scenario()
    assert sc.noise_std == 0 and sc.rhc.H == H < sc.T - 1
    return _oracle_run(sc)


def test_the_oracle_is_the_optimum_of_its_own_horizon_problem() -> None:
    """The KKT solve against brute force: random feasible perturbations never do better."""
    sc = _scenario()
    Mx, Mu, C, Qbar = _joint_weights(sc)
    X0 = sc.x0.reshape(-1)
    t, h = 2, H
    U, X = _open_loop(sc, X0, t, h)
    Aj, Bj = np.kron(np.eye(sc.n), sc.A), np.kron(np.eye(sc.n), sc.B)

    def cost(Us: np.ndarray) -> float:
        Xk, total = X0, 0.0
        for tau in range(h):
            total += Us[tau] @ Mu @ Us[tau]
            Xk = Aj @ Xk + Bj @ Us[tau]
            total += Xk @ Mx @ Xk - 2 * (C.T @ Qbar @ sc.s[t + tau]) @ Xk
        return float(total)

    Xk = X0
    for tau in range(h):  # the plan obeys the dynamics
        Xk = Aj @ Xk + Bj @ U[tau]
        np.testing.assert_allclose(X[tau], Xk, atol=1e-10)
    best = cost(U)
    rng = np.random.default_rng(0)
    for _ in range(50):
        assert cost(U + 1e-3 * rng.standard_normal(U.shape)) > best


@pytest.mark.parametrize("method", ["decomposed", "centralized"])
def test_rhc_at_a_short_horizon_follows_the_joint_oracle(method: str, oracle) -> None:
    x_ref, u_ref = oracle
    res = simulate(_scenario(), method)
    assert res.max_slack == 0.0 and res.max_violation == 0.0  # the boxes never bind
    assert np.abs(u_ref).max() < 50  # (checked on the oracle too: far inside +-500)
    np.testing.assert_allclose(res.u, u_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.x, x_ref, rtol=0, atol=1e-6)


def test_the_horizon_h_differs_from_h_minus_1_and_from_lq() -> None:
    """The oracle has teeth: the same loop at H - 1 (or the full horizon) gives other actions."""
    sc = _scenario()
    _, u_ref = _oracle_run(sc)
    _, u_short = _oracle_run(sc, H - 1)
    _, u_full = _oracle_run(sc, T)
    assert np.abs(u_short - u_ref).max() > 1e-3
    assert np.abs(u_full - u_ref).max() > 1e-3


def test_every_plan_has_the_horizon_of_the_table() -> None:
    sc = _scenario()
    d_x, d_u = sc.d_x, sc.d_u
    public = public_of(sc)
    gauge = make_gauge_for(public, "decomposed")
    glob = GlobalPolicy(sc, gauge, boxes_for(sc, gauge, public))
    rhc = RecedingHorizon(sc.A, sc.B, sc.Q, sc.R, T=T, H=H, v_box=(np.full(d_u, -1e3), np.full(d_u, 1e3)),
                          y_box=(np.full(d_x, -np.inf), np.full(d_x, np.inf)), penalty=1e4)
    q = np.zeros((T, d_x))
    y = np.ones(d_x)
    for k, h in enumerate(HORIZONS):
        assert rhc.horizon(k) == h and glob.horizon(k) == h, k
        rhc.first_action(k, y, q)
        if h:
            assert rhc.last_actions.shape == (h, d_u) and rhc.last_plan.shape == (h, d_x), k
        else:
            assert rhc.last_actions is None and rhc.last_plan is None
        vbar = glob.global_action(k, y)
        # The cloud's broadcast: slack, vbar, then the whole plan (h actions, h states).
        assert glob.solution(k, vbar).size == 1 + d_u + h * (d_u + d_x), k

