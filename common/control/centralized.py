"""Centralized reference solvers over the joint state of all n agents (the oracles).

* LQ (Problem 1): a Riccati recursion on the joint system, built from the cost as written in
  eq. (per_step_cost); no gauge transformation is used.
* RHC (Problem 2): one sparse QP per step over the joint trajectory, solved with piqp, with
  Problem 2's constraints on every agent and on the deep state and deep action; for
  sub-populations (Section 4A) each agent has its population's (A, B, Q, R).

The deep state and deep action are explicit variables tied to the agents by equalities. The
global term |xbar - s|_Qbar may be indefinite (Example 1 has Qbar = I - Q), so the Hessian is
written as the sum of squares (1/n) sum_i gamma_i |x_i - kappa_i xbar|_Q + |xbar|_{Q/mu + Qbar},
which equals (1/n) sum_i gamma_i |x_i|_Q + |xbar|_Qbar wherever xbar = (1/n) sum alpha_i x_i
(kappa_i = alpha_i / (gamma_i mu)) and is positive semi-definite under Assumption 1. With
sub-populations the same per population (common/model/populations.py's derivation): deep states
xbar_s, kappa_i = alpha_i / (gamma_i mu_s), and |(xbar_s)_s|_{diag(Q_s/mu_s) + 11' (x) Qbar},
positive semi-definite as parse_populations checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from deepteams.common.control.qp import QPSettings, SparseQP
from deepteams.common.control.riccati import corrections, riccati
from deepteams.common.model.scenario import Scenario

__all__ = ["JointLQ", "CentralizedRHC", "Group"]


class JointLQ:
    """Optimal joint feedback u_k = theta_k X_k + L_k g_{k+1}, X = (x_1, ..., x_n) stacked."""

    def __init__(self, sc: Scenario) -> None:
        n = sc.n
        In = np.eye(n)
        C = sc.alpha[None, :] / n  # (1, n)
        self.A = np.kron(In, sc.A)
        self.B = np.kron(In, sc.B)
        Qj = np.kron(np.diag(sc.gamma / n), sc.Q) + np.kron(C.T @ C, sc.Qbar)
        Rj = np.kron(np.diag(sc.gamma / n), sc.R) + np.kron(C.T @ C, sc.Rbar)
        # Linear terms: (gamma_i / n) Q r_i + (alpha_i / n) Qbar s_t, stacked over agents.
        local = ((sc.gamma / n)[:, None] * (sc.r @ sc.Q.T)).reshape(-1)
        q = local[None, :] + np.kron(C, sc.qbar).reshape(sc.T, -1)
        self.gains = riccati(self.A, self.B, 0.5 * (Qj + Qj.T), 0.5 * (Rj + Rj.T), sc.T)
        self.g = corrections(self.gains, q)
        self.T = sc.T
        self.n, self.d_u = n, sc.d_u

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        """x (n, d_x) -> u (n, d_u)."""
        if k >= self.T - 1:
            return np.zeros((self.n, self.d_u))
        X = x.reshape(-1)
        return (self.gains.theta[k] @ X + self.gains.L[k] @ self.g[k + 1]).reshape(self.n, -1)


@dataclass(frozen=True)
class Group:
    """Agents that share (A, B, Q, R): the whole team, or one sub-population (Section 4A)."""

    members: np.ndarray  # (m,) agent ids
    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray


class _HorizonProblem:
    """The joint QP for one horizon length h; only b and c change between steps.

    Over the groups g (the team, or its sub-populations): agent states and actions, one deep
    state and action per group with a deep state (mu_g > 0), xbar_g = (1/n) sum_{N_g} alpha_i x_i,
    and Problem 2's boxes on every agent and on the sums xbar = sum_g xbar_g, ubar likewise.
    With one group this is the base model's QP (the deep action box as variable bounds).
    """

    def __init__(self, sc: Scenario, h: int, settings: QPSettings, groups: tuple[Group, ...],
                 alpha: np.ndarray, gamma: np.ndarray) -> None:
        n, d_x, d_u = sc.n, sc.d_x, sc.d_u
        c = sc.constraints
        assert c is not None
        of = np.empty(n, dtype=int)
        for k, grp in enumerate(groups):
            of[grp.members] = k
        mu = np.array([float(np.sum(alpha[g.members] ** 2 / gamma[g.members])) / n for g in groups])
        act = np.flatnonzero(mu > 0)
        slot = {int(k): j for j, k in enumerate(act)}
        S = act.size
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = np.where(mu[of] > 0, alpha / (gamma * mu[of]), 0.0)
        mat = [groups[k] for k in of]  # each agent's group
        nX, nXb, nU, nUb = h * n * d_x, h * S * d_x, h * n * d_u, h * S * d_u
        self.h, self.n, self.d_x, self.d_u = h, n, d_x, d_u
        self.offsets = np.cumsum([0, nX, nXb, nU, nUb])

        def lifted(W: str, Wbar: np.ndarray, d: int) -> sp.spmatrix:
            """One stage's Hessian over (z_1..z_n, zbar_1..zbar_S) of (1/n) sum_i gamma_i
            |z_i - kappa_i zbar_g(i)|_{W_g} + |(zbar_g)_g|_{diag(W_g/mu_g) + 11' (x) Wbar}."""
            g = gamma / n
            zz = sp.block_diag([g[i] * getattr(mat[i], W) for i in range(n)])
            zb = sp.lil_matrix((n * d, S * d))
            for i in range(n):
                if kappa[i] != 0:
                    j = slot[int(of[i])]
                    zb[i * d:(i + 1) * d, j * d:(j + 1) * d] = -(g[i] * kappa[i]) * getattr(mat[i], W)
            blocks = []
            for k in act:
                Wk = getattr(groups[k], W)
                members = groups[k].members
                blocks.append(float((g[members] * kappa[members] ** 2).sum()) * Wk + Wk / mu[k])
            bb = sp.block_diag(blocks) + sp.kron(np.ones((S, S)), Wbar)
            return sp.bmat([[zz, zb.tocsr()], [zb.T.tocsr(), bb]])

        def per_stage(block: sp.spmatrix, m: int) -> sp.spmatrix:
            """One stage's block over (z_1..z_n, zbar), repeated over the horizon in the
            variable order [Z_1..Z_h, Zbar_1..Zbar_h]."""
            blk = block.tocsr()
            Haa = sp.kron(sp.eye(h), blk[:m, :m])
            Hab = sp.kron(sp.eye(h), blk[:m, m:])
            Hbb = sp.kron(sp.eye(h), blk[m:, m:])
            return sp.bmat([[Haa, Hab], [Hab.T, Hbb]])

        Hx = per_stage(lifted("Q", sc.Qbar, d_x), n * d_x)
        Hu = per_stage(lifted("R", sc.Rbar, d_u), n * d_u)
        # The deep sums xbar = sum_g xbar_g (per step) from the stacked Zbar_1..Zbar_h.
        sum_x = sp.kron(sp.eye(h), sp.kron(np.ones((1, S)), sp.eye(d_x)), format="csr")
        sum_u = sp.kron(sp.eye(h), sp.kron(np.ones((1, S)), sp.eye(d_u)), format="csr")
        # Slack variables for finite state bounds (soft, exact L1 penalty).
        x_lo, x_hi = np.tile(c.x_min, h * n), np.tile(c.x_max, h * n)
        xb_lo, xb_hi = np.tile(c.xbar_min, h), np.tile(c.xbar_max, h)
        s_lo, s_hi = np.concatenate([x_lo, xb_lo]), np.concatenate([x_hi, xb_hi])
        rows = np.flatnonzero(np.isfinite(s_lo) | np.isfinite(s_hi))
        n_s = rows.size
        Hs = sp.csr_matrix((n_s, n_s))
        P = sp.block_diag([2 * Hx, 2 * Hu, Hs], format="csc")
        nz = nX + nXb + nU + nUb + n_s
        self.nz = nz
        # Equalities: dynamics and the deep-state / deep-action definitions.
        Aj = sp.block_diag([m.A for m in mat], format="csr")
        Bj = sp.block_diag([m.B for m in mat], format="csr")
        shift = sp.eye(h, k=-1)
        dyn_X = sp.kron(sp.eye(h), sp.eye(n * d_x)) - sp.kron(shift, Aj)
        dyn_U = -sp.kron(sp.eye(h), Bj)
        C = sp.lil_matrix((S, n))  # row j: alpha_i / n on the members of the j-th active group
        for row, k in enumerate(act.tolist()):
            C[row, groups[k].members] = alpha[groups[k].members] / n
        Cx = sp.kron(C.tocsr(), sp.eye(d_x))
        Cu = sp.kron(C.tocsr(), sp.eye(d_u))
        Z = sp.csr_matrix
        Aeq = sp.bmat([
            [dyn_X, Z((nX, nXb)), dyn_U, Z((nX, nUb)), Z((nX, n_s))],
            [-sp.kron(sp.eye(h), Cx), sp.eye(nXb), Z((nXb, nU)), Z((nXb, nUb)), Z((nXb, n_s))],
            [Z((nUb, nX)), Z((nUb, nXb)), -sp.kron(sp.eye(h), Cu), sp.eye(nUb), Z((nUb, n_s))],
        ], format="csc")
        self.Aj = Aj
        self.b = np.zeros(Aeq.shape[0])
        # Soft state rows: s - slack <= hi, -s - slack <= -lo, on the agents and the deep sums.
        G = None
        h_u = None
        state = sp.block_diag([sp.eye(nX), sum_x], format="csr")  # (h n d_x + h d_x, nX + nXb)
        if n_s:
            Sel = state[rows]
            fin_hi = np.isfinite(s_hi[rows])
            fin_lo = np.isfinite(s_lo[rows])
            I_s = sp.eye(n_s, format="csr")
            top = sp.hstack([Sel[fin_hi], Z((int(fin_hi.sum()), nU + nUb)), -I_s[fin_hi]])
            bot = sp.hstack([-Sel[fin_lo], Z((int(fin_lo.sum()), nU + nUb)), -I_s[fin_lo]])
            G = sp.vstack([top, bot], format="csc")
            h_u = np.concatenate([s_hi[rows][fin_hi], -s_lo[rows][fin_lo]])
        x_l = np.full(nz, -np.inf)
        x_u = np.full(nz, np.inf)
        o = self.offsets
        x_l[o[2]:o[3]], x_u[o[2]:o[3]] = np.tile(c.u_min, h * n), np.tile(c.u_max, h * n)
        ub_lo, ub_hi = np.tile(c.ubar_min, h), np.tile(c.ubar_max, h)
        if S == 1:  # the deep action is a variable: its box is a bound
            x_l[o[3]:o[4]], x_u[o[3]:o[4]] = ub_lo, ub_hi
        else:  # hard rows on the sums of the groups' deep actions
            G, h_u = _hard_rows(G, h_u, sum_u, ub_lo, ub_hi, o[3], nz)
        x_l[o[4]:], x_u[o[4]:] = 0.0, np.inf
        self.c = np.zeros(nz)
        self.c[o[4]:] = 2.0 * sc.rhc.penalty / n
        self.local_lin = np.concatenate([-2.0 * (gamma[i] / n) * (mat[i].Q @ sc.r[i]) for i in range(n)])
        self.S = S
        self.qp = SparseQP(P, self.c, A=Aeq, b=self.b, G=G, h_u=h_u, x_l=x_l, x_u=x_u,
                           settings=settings, what=f"centralized RHC (h={h})")

    def solve(self, x: np.ndarray, qbar_window: np.ndarray) -> tuple[np.ndarray, float]:
        """First joint action (n, d_u) and the largest slack, from joint state x (n, d_x)."""
        o = self.offsets
        self.b[: self.n * self.d_x] = self.Aj @ x.reshape(-1)
        self.c[o[0]:o[1]] = np.tile(self.local_lin, self.h)
        # |xbar|_Qbar - 2 qbar' xbar with xbar = sum_g xbar_g: the linear term on every group.
        self.c[o[1]:o[2]] = np.tile(-2.0 * qbar_window, (1, self.S)).reshape(-1)
        z = self.qp.solve(c=self.c, b=self.b)
        u0 = z[o[2]:o[2] + self.n * self.d_u].reshape(self.n, self.d_u)
        slack = float(z[o[4]:].max()) if z.size > o[4] else 0.0
        return u0.copy(), max(slack, 0.0)


def _hard_rows(G, h_u, rows: sp.spmatrix, lo: np.ndarray, hi: np.ndarray, at: int, nz: int):
    """G, h_u with rows lo <= M z[at:at + M.shape[1]] <= hi appended (finite sides only)."""
    M = sp.hstack([sp.csr_matrix((rows.shape[0], at)), rows,
                   sp.csr_matrix((rows.shape[0], nz - at - rows.shape[1]))], format="csr")
    fin_hi, fin_lo = np.isfinite(hi), np.isfinite(lo)
    parts = [] if G is None else [G]
    parts += [M[fin_hi], -M[fin_lo]]
    bounds = [] if h_u is None else [h_u]
    bounds += [hi[fin_hi], -lo[fin_lo]]
    return sp.vstack(parts, format="csc"), np.concatenate(bounds)


class CentralizedRHC:
    """Receding-horizon control of Problem 2 over the joint state (the baseline to beat).

    ``groups`` (with their factors ``alpha``, ``gamma``): the sub-populations of Section 4A,
    each with its own (A, B, Q, R); default: the scenario's team as one group."""

    def __init__(self, sc: Scenario, settings: QPSettings = QPSettings(eps_abs=1e-9, eps_rel=1e-9),
                 groups: tuple[Group, ...] | None = None, alpha: np.ndarray | None = None,
                 gamma: np.ndarray | None = None):
        self.sc = sc
        self.settings = settings
        self.groups = groups if groups is not None else (Group(np.arange(sc.n), sc.A, sc.B, sc.Q, sc.R),)
        self.alpha = sc.alpha if alpha is None else alpha
        self.gamma = sc.gamma if gamma is None else gamma
        self._problems: dict[int, _HorizonProblem] = {}
        self.last_slack = 0.0

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        sc = self.sc
        h = min(sc.rhc.H, sc.T - 1 - k)
        if h <= 0:
            self.last_slack = 0.0
            return np.zeros((sc.n, sc.d_u))
        if h not in self._problems:
            self._problems[h] = _HorizonProblem(sc, h, self.settings, self.groups, self.alpha, self.gamma)
        u, self.last_slack = self._problems[h].solve(x, sc.qbar[k + 1:k + 1 + h])
        return u
