"""The local (Problem 3) and global (Problem 4) receding-horizon QPs.

Both are the same condensed tracking QP over a horizon of h steps::

    min_v  sum_{tau=1..h} |y_tau|_Q - 2 q_tau' y_tau  +  sum_{tau=0..h-1} |v_tau|_R
    s.t.   y_{tau+1} = A y_tau + B v_tau,  y_0 given,
           v_lo <= v_tau <= v_hi                       (hard),
           y_lo - sigma <= y_tau <= y_hi + sigma,  sigma >= 0   (soft, exact L1 penalty)

The state box is soft so that a run never stops on recursive infeasibility (the realized deep
state may leave the global plan, Section 3B); with a penalty above the constraint multipliers
the soft solution is the hard one whenever the hard problem is feasible, and any slack left is
reported. The horizon shrinks at the end of the run (t + h <= T) so that H = T reproduces the
finite-horizon LQ solution (Remark after Theorem 3). Matrices are built once per horizon length;
each solve only updates the vector c (and h_u for state constraints).

A solve may also be given boxes that change along the horizon (:class:`StepBounds`, the
announced split of docs/split.md): they replace the template's boxes for that solve only,
through piqp's vector updates (x_l, x_u, h_u), so the matrices stay shared.

**The exact fast path.** Before calling piqp, a solve computes the unconstrained minimizer
v* = -P_v^{-1} c of the quadratic (no boxes, zero slack) and its plan y* = Phi y0 + Gamma v*. If
v* lies in its action box and y* in its state box, (v*, 0) is returned and piqp is not called.

*Why (v*, 0) is then the optimum.* Write the QP over z = (v, sigma) as
min f(v) + penalty 1'sigma over the set F of its constraints, f(v) = 1/2 v'P_v v + c'v with P_v
positive definite (R > 0). Drop every constraint but sigma >= 0: the relaxation
min {f(v) + penalty 1'sigma : sigma >= 0} separates, and since penalty > 0 its unique minimizer is
(v*, 0), where grad f(v*) = 0. Its value is a lower bound on the QP's value (F is a subset of
the relaxation's set). If v* meets v_lo <= v* <= v_hi and y_lo <= y* <= y_hi, then (v*, 0) is in F
(the soft rows y(v) - sigma <= y_hi, y_lo <= y(v) + sigma hold with sigma = 0): a feasible point
that attains the lower bound, hence optimal for the QP, and the only optimum (the objective is
strictly convex in v, and any sigma > 0 at this v costs penalty * sigma more). The check has no
tolerance: ``lo <= value <= hi`` on the very numbers returned, so a fast answer is feasible as
returned; it is the exact minimizer up to the rounding of a few products (~1e-16 relative),
where piqp stops at eps = 1e-10. When any bound would be violated, piqp solves the QP as before.

The local problems of a team share their template and have constant references
(q_tau = Q dr), so their minimizers are linear in (y0, dr):
:meth:`RecedingHorizon.unconstrained_rows` computes them for many agents at once with
elementwise products and sums only, in a fixed order (:func:`rows_times`): row i is the same
bits whether it is computed alone (an agent process) or among 10^5 rows (the in-process
simulator), which BLAS products of different shapes do not promise.
:meth:`RecedingHorizon.stacked_rows` is the same with the boxes stacked as [v*; y*] is (the
team's and the batched groups' check, in half the array operations).

**The active-set path** (:meth:`RecedingHorizon.box_rows`, same constant-reference rows) answers
QPs whose action box binds but no state row: it guesses which action bounds are active (first
from where v* leaves its box), solves the equality-constrained QP (those components at their
bound, the gradient zero on the others) and accepts the point only if it meets the KKT
conditions of the QP, checked on the returned numbers without tolerance: the free components
in their box, the multipliers (the gradient on the active components) of the right sign
(>= 0 at a lower bound, <= 0 at an upper one), and the plan inside every state box (so zero
slack, as for v*). A convex QP's KKT point is its optimum: the same argument with the bounds
that bind kept in the relaxation. Otherwise the guess is updated (primal-dual active set: add
the violated bounds, drop the wrong-signed ones) up to a few times, then piqp. Each row's
linear system is solved on its own (numpy's stacked solve factors each matrix separately, so
again a row's bits do not depend on the batch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.control.qp import DenseQP, QPSettings

__all__ = ["HorizonTemplate", "HorizonQP", "RecedingHorizon", "StepBounds", "FAR", "STATS",
           "FastPathStats", "rows_times", "inside_rows", "price_shift"]

# A state row of the template that one agent does not need (its side is infinite) gets this
# bound instead: piqp drops a row of G for good once its bound is infinite.
FAR = 1e12


class FastPathStats:
    """How many horizon QPs took the exact fast path and how many went to piqp, by kind
    ("local" or "global", from the controller's name). Process-wide; benchmarks reset it."""

    def __init__(self) -> None:
        self.fast = {"local": 0, "global": 0}  # without piqp (unconstrained or active-set answer)
        self.box = {"local": 0, "global": 0}  # of which by the active-set path (box_rows)
        self.solver = {"local": 0, "global": 0}

    def reset(self) -> None:
        type(self).__init__(self)

    @staticmethod
    def kind(what: str) -> str:
        return "global" if "global" in what else "local"

    def fraction(self, kind: str | None = None) -> float:
        kinds = [kind] if kind else list(self.fast)
        fast = sum(self.fast[k] for k in kinds)
        total = fast + sum(self.solver[k] for k in kinds)
        return fast / total if total else float("nan")

    def as_dict(self) -> dict:
        return {"fast": dict(self.fast), "box": dict(self.box), "solver": dict(self.solver)}


STATS = FastPathStats()


def rows_times(Z: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Z @ W for Z (m, p), W (p, q), as sum_j Z[:, j] W[j] in the order j = 0..p-1.

    Elementwise products and sums only (no BLAS): every entry is computed by the same IEEE
    operations in the same order whatever m, so a row computed alone equals the same row
    computed in a batch to the last bit.
    """
    m, p = Z.shape
    if m * W.shape[1] <= _ACCUMULATE_MAX:
        # The same sum in one call: add.accumulate is sequential by definition (r_j = r_{j-1}
        # + P_j), so these are the loop's operations in the loop's order, 5x faster for one row.
        # Only for a few rows: its inner loop runs 5-30x slower per element than the column
        # loop's, which wins from ~10 rows of 20 columns on (a group of 500 agents' active set
        # took 2x solve's time per row in rows_times with the old bound, m p q <= 2^16).
        return np.add.accumulate(Z[:, :, None] * W[None, :, :], axis=1)[:, -1]
    out = Z[:, 0:1] * W[0]
    for j in range(1, p):
        out += Z[:, j:j + 1] * W[j]
    return out


_ACCUMULATE_MAX = 256
"""Largest m q (rows times columns of the result) for which :func:`rows_times` builds the
(m, p, q) products at once and sums them with add.accumulate (one agent's products: m = 1)."""


def price_shift(tpl: HorizonTemplate, price: np.ndarray) -> np.ndarray:
    """[K p; Gamma K p] (h (d_u + d_x),): how a linear term p moves the minimizer [v*; y*].

    v* = K c is linear in c, so adding w p to c adds w times this to [v*; y*]; one product
    for all agents, scaled elementwise per agent (the same bits alone or in a batch).
    """
    Kp = tpl.K @ price
    return np.concatenate((Kp, tpl.Gamma @ Kp))


def inside_rows(V: np.ndarray, Y: np.ndarray, v_lo, v_hi, y_lo, y_hi) -> np.ndarray:
    """(m,) bools: row i of V in [v_lo, v_hi] and of Y in [y_lo, y_hi] (sides (k,) or (m, k)).

    Exact comparisons (no tolerance); an infinite side is always met.
    """
    ok = (v_lo <= V).all(axis=1)
    ok &= (v_hi >= V).all(axis=1)
    ok &= (y_lo <= Y).all(axis=1)
    ok &= (y_hi >= Y).all(axis=1)
    return ok


@dataclass(frozen=True)
class StepBounds:
    """Boxes per step of one horizon, stacked: v_lo, v_hi (h d_u,) for v_0..v_{h-1}, y_lo, y_hi
    (h d_x,) for y_1..y_h. State sides must be finite (use +-_FAR for a side that is not)."""

    v_lo: np.ndarray
    v_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray


@dataclass(frozen=True)
class HorizonTemplate:
    """Matrices shared by every QP with the same model and horizon h (built once)."""

    h: int
    Phi: np.ndarray  # (h d_x, d_x): stacked A^tau
    Gamma: np.ndarray  # (h d_x, h d_u)
    P: np.ndarray  # (nz, nz) Hessian over [v; sigma]
    c_y0: np.ndarray  # (h d_u, d_x): c = c_y0 y0 - Gamma' q
    GammaT: np.ndarray  # (h d_u, h d_x)
    v_lo: np.ndarray
    v_hi: np.ndarray
    rows_hi: np.ndarray  # indices into stacked y with finite upper bound
    rows_lo: np.ndarray
    y_hi: np.ndarray  # stacked (h d_x,)
    y_lo: np.ndarray
    G: np.ndarray | None
    penalty: float
    n_slack: int
    K: np.ndarray  # (h d_u, h d_u) = -P_v^{-1}: the unconstrained minimizer is v* = K c
    # Constant references (q_tau = Q r for every tau): [v*; y*] = W' [y0; r], W (2 d_x, h(d_u + d_x)).
    W: np.ndarray
    Wc: np.ndarray  # (2 d_x, h d_u): c = Wc' [y0; r] for constant references

    @staticmethod
    def build(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, h: int,
              v_box: tuple[np.ndarray, np.ndarray], y_box: tuple[np.ndarray, np.ndarray],
              penalty: float) -> HorizonTemplate:
        d_x, d_u = B.shape
        Phi = np.zeros((h * d_x, d_x))
        Gamma = np.zeros((h * d_x, h * d_u))
        Ak = np.eye(d_x)
        powers = []
        for tau in range(h):
            powers.append(Ak)
            Ak = A @ Ak
            Phi[tau * d_x:(tau + 1) * d_x] = Ak
        for tau in range(h):  # y_{tau+1} = sum_{j<=tau} A^{tau-j} B v_j
            for j in range(tau + 1):
                Gamma[tau * d_x:(tau + 1) * d_x, j * d_u:(j + 1) * d_u] = powers[tau - j] @ B
        Qt = np.kron(np.eye(h), Q)
        Rt = np.kron(np.eye(h), R)
        Pv = Gamma.T @ Qt @ Gamma + Rt
        Pv = 0.5 * (Pv + Pv.T)
        y_lo = np.tile(y_box[0], h)
        y_hi = np.tile(y_box[1], h)
        rows_hi = np.flatnonzero(np.isfinite(y_hi))
        rows_lo = np.flatnonzero(np.isfinite(y_lo))
        slack_rows = np.union1d(rows_hi, rows_lo)
        n_slack = slack_rows.size
        nv = h * d_u
        P = np.zeros((nv + n_slack, nv + n_slack))
        P[:nv, :nv] = Pv
        K = -np.linalg.inv(Pv)
        K = 0.5 * (K + K.T)
        c_y0 = Gamma.T @ Qt @ Phi
        # c = c_y0 y0 - Gamma' tile(Q r) = c_y0 y0 - (sum_tau Gamma_tau') Q r.
        G_sum = Gamma.T.reshape(h * d_u, h, d_x).sum(axis=1)
        Mv_y, Mv_r = K @ c_y0, -K @ G_sum @ Q
        W = np.vstack([np.hstack([Mv_y.T, (Phi + Gamma @ Mv_y).T]),
                       np.hstack([Mv_r.T, (Gamma @ Mv_r).T])])
        G = None
        if n_slack:
            slot = {int(r): k for k, r in enumerate(slack_rows)}
            G = np.zeros((rows_hi.size + rows_lo.size, nv + n_slack))
            for k, r in enumerate(rows_hi):
                G[k, :nv] = Gamma[r]
                G[k, nv + slot[int(r)]] = -1.0
            for k, r in enumerate(rows_lo):
                G[rows_hi.size + k, :nv] = -Gamma[r]
                G[rows_hi.size + k, nv + slot[int(r)]] = -1.0
        return HorizonTemplate(
            h=h, Phi=Phi, Gamma=Gamma, P=P, c_y0=c_y0, GammaT=Gamma.T.copy(),
            v_lo=np.tile(v_box[0], h), v_hi=np.tile(v_box[1], h), rows_hi=rows_hi,
            rows_lo=rows_lo, y_hi=y_hi, y_lo=y_lo, G=G, penalty=penalty, n_slack=n_slack,
            K=K, W=np.ascontiguousarray(W),
            Wc=np.ascontiguousarray(np.vstack([c_y0.T, -(G_sum @ Q).T])),
        )


class HorizonQP:
    """One piqp instance for one template (one agent, one horizon length).

    The piqp instance is set up at the first solve that needs it: a solve that takes the fast
    path (module docstring) never touches piqp.
    """

    def __init__(self, tpl: HorizonTemplate, settings: QPSettings, what: str) -> None:
        self.tpl = tpl
        self.settings = settings
        self.what = what
        self.kind = FastPathStats.kind(what)
        self._qp: DenseQP | None = None

    def _solver(self) -> DenseQP:
        if self._qp is None:
            tpl = self.tpl
            nv = tpl.v_lo.size
            c = np.concatenate([np.zeros(nv), np.full(tpl.n_slack, tpl.penalty)])
            x_l = np.concatenate([tpl.v_lo, np.zeros(tpl.n_slack)])
            x_u = np.concatenate([tpl.v_hi, np.full(tpl.n_slack, np.inf)])
            h_u = None if tpl.G is None else np.zeros(tpl.G.shape[0])
            self._c = c
            self._x_l, self._x_u = x_l.copy(), x_u.copy()  # buffers for per-solve boxes
            self._qp = DenseQP(tpl.P, c, G=tpl.G, h_u=h_u, x_l=x_l, x_u=x_u,
                               settings=self.settings, what=self.what)
        return self._qp

    def solve(self, y0: np.ndarray, q: np.ndarray, bounds: StepBounds | None = None, *,
              try_fast: bool = True, price: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, float]:
        """(v (h, d_u), planned y_1..y_h (h, d_x), largest slack) for y0 (d_x,), q (h, d_x).

        ``bounds``: this solve's boxes per step instead of the template's. ``try_fast``: first
        try the unconstrained minimizer (module docstring); False when the caller already did.
        ``price`` (h d_u,): a linear term added to the objective's, c'v (the tight split's
        price of the deep state, docs/split.md).
        """
        tpl = self.tpl
        nv = tpl.v_lo.size
        d_u = nv // tpl.h
        c_v = tpl.c_y0 @ y0 - tpl.GammaT @ q.reshape(-1)
        if price is not None:
            c_v = c_v + price
        free = tpl.Phi @ y0
        if bounds is None:
            v_lo, v_hi, y_lo, y_hi = tpl.v_lo, tpl.v_hi, tpl.y_lo, tpl.y_hi
        else:
            v_lo, v_hi, y_lo, y_hi = bounds.v_lo, bounds.v_hi, bounds.y_lo, bounds.y_hi
        if try_fast:
            v = tpl.K @ c_v
            y = free + tpl.Gamma @ v
            if inside_rows(v[None, :], y[None, :], v_lo, v_hi, y_lo, y_hi)[0]:
                STATS.fast[self.kind] += 1
                return v.reshape(tpl.h, d_u), y.reshape(tpl.h, -1), 0.0
        qp = self._solver()
        c = self._c
        c[:nv] = c_v
        h_u = None
        x_l = x_u = None
        if bounds is not None:
            x_l, x_u = self._x_l, self._x_u
            x_l[:nv] = bounds.v_lo
            x_u[:nv] = bounds.v_hi
        if tpl.G is not None:
            h_u = np.concatenate([y_hi[tpl.rows_hi] - free[tpl.rows_hi],
                                  free[tpl.rows_lo] - y_lo[tpl.rows_lo]])
        z = qp.solve(c=c, h_u=h_u, x_l=x_l, x_u=x_u)
        STATS.solver[self.kind] += 1
        v = z[:nv]
        y = free + tpl.Gamma @ v
        slack = float(z[nv:].max()) if tpl.n_slack else 0.0
        return v.reshape(tpl.h, d_u), y.reshape(tpl.h, -1), max(slack, 0.0)


class RecedingHorizon:
    """Receding-horizon controller over a run of T steps for one subsystem (agent or global).

    ``act(k, y, q)`` at 0-based step k (time t = k + 1) with the linear terms q of the whole run
    (T, d_x) returns the first action; the horizon is h = min(H, T - 1 - k).
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *, T: int,
                 H: int, v_box, y_box, penalty: float, settings: QPSettings = QPSettings(),
                 templates: dict[int, HorizonTemplate] | None = None, what: str = "RHC") -> None:
        self.A, self.B, self.Q, self.R = A, B, Q, R
        self.T, self.H = T, H
        self.v_box, self.y_box, self.penalty = v_box, y_box, penalty
        self.settings = settings
        self.templates = templates if templates is not None else {}
        self.what = what
        self.kind = FastPathStats.kind(what)
        self._qps: dict[int, HorizonQP] = {}
        self._box: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.last_slack = 0.0
        self.last_plan: np.ndarray | None = None  # planned y_1..y_h (h, d_x) of the last solve
        self.last_actions: np.ndarray | None = None  # its v_0..v_{h-1} (h, d_u)

    def template(self, h: int) -> HorizonTemplate:
        if h not in self.templates:
            self.templates[h] = HorizonTemplate.build(
                self.A, self.B, self.Q, self.R, h, self.v_box, self.y_box, self.penalty
            )
        return self.templates[h]

    def horizon(self, k: int) -> int:
        """h = min(H, T - 1 - k): the number of actions planned at 0-based step k."""
        return min(self.H, self.T - 1 - k)

    def first_action(self, k: int, y: np.ndarray, q: np.ndarray, bounds: StepBounds | None = None, *,
            try_fast: bool = True, price: np.ndarray | None = None) -> np.ndarray:
        h = self.horizon(k)
        d_u = self.B.shape[1]
        if h <= 0:
            self.last_slack, self.last_plan, self.last_actions = 0.0, None, None
            return np.zeros(d_u)  # u_T = 0
        if h not in self._qps:
            self._qps[h] = HorizonQP(self.template(h), self.settings, f"{self.what} (h={h})")
        if bounds is None and price is None:
            v, plan, slack = self._qps[h].solve(y, q[k + 1:k + 1 + h], try_fast=try_fast)
        else:
            v, plan, slack = self._qps[h].solve(y, q[k + 1:k + 1 + h], bounds, try_fast=try_fast,
                                                price=price)
        self.last_slack, self.last_plan, self.last_actions = slack, plan, v.copy()
        return v[0].copy()

    def hessian(self, h: int) -> np.ndarray:
        """P_v (h d_u, h d_u), contiguous: the Hessian of the QP of horizon h over v (made once)."""
        return self._box_matrices(h)[0]

    def _box_matrices(self, h: int) -> tuple[np.ndarray, np.ndarray]:
        """(P_v (nv, nv) contiguous, I_nv) of horizon h, made once."""
        mats = self._box.get(h)
        if mats is None:
            nv = self.template(h).v_lo.size
            mats = self._box[h] = (np.ascontiguousarray(self.template(h).P[:nv, :nv]), np.eye(nv))
        return mats

    def unconstrained_rows(self, h: int, y0: np.ndarray, ref: np.ndarray, v_lo, v_hi, y_lo,
                           y_hi, offset: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fast path of m QPs of horizon h >= 1 with constant references q_tau = Q ref.

        y0, ref: (m, d_x). Box sides: (h d_u,) / (h d_x,) for all rows, or (m, ...) per row (the
        template's boxes: ``template(h).v_lo`` etc.). Returns (V (m, h d_u), Y (m, h d_x), ok
        (m,)): the unconstrained minimizers, their plans, and whether each lies in its boxes,
        in which case it is that QP's optimum (module docstring). Row i does not depend on the
        other rows, to the last bit (:func:`rows_times`). Rows with ok are counted as fast.
        ``offset`` (m, h (d_u + d_x)): added to the minimizers [v*; y*] (row i: w_i times
        :func:`price_shift`, the tight split's price) before the check.
        """
        tpl = self.template(h)
        nv = tpl.v_lo.size
        VY = rows_times(np.concatenate([y0, ref], axis=1), tpl.W)
        if offset is not None:
            VY = VY + offset
        V, Y = VY[:, :nv], VY[:, nv:]
        ok = inside_rows(V, Y, v_lo, v_hi, y_lo, y_hi)
        STATS.fast[self.kind] += int(ok.sum())
        return V, Y, ok

    def stacked_rows(self, h: int, y0: np.ndarray, ref: np.ndarray, lo, hi,
                     offset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`unconstrained_rows` with the boxes stacked as the minimizer is: ``lo, hi``
        over [v_0..v_{h-1}; y_1..y_h], (h (d_u + d_x),) for all rows or (m, ...) per row.

        Returns (VY (m, h (d_u + d_x)), ok (m,)): the same minimizers and the same verdicts (the
        same comparisons on the same numbers) in half the array operations, which is what a
        group of a few hundred rows pays per step (its rows cost as the team's; its calls do not
        shrink with it). Rows with ok are counted as fast.
        """
        VY = rows_times(np.concatenate([y0, ref], axis=1), self.template(h).W)
        if offset is not None:
            VY += offset
        ok = (lo <= VY).all(axis=1)
        ok &= (hi >= VY).all(axis=1)
        STATS.fast[self.kind] += int(ok.sum())
        return VY, ok

    def box_rows(self, h: int, y0: np.ndarray, ref: np.ndarray, V0: np.ndarray, v_lo, v_hi,
                 y_lo, y_hi, max_iter: int = 8, price: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The active-set path (module docstring) for m rows of :meth:`unconstrained_rows`.

        ``V0`` (m, h d_u): their unconstrained minimizers (the first guess of the active set).
        Returns (V, Y, ok) as unconstrained_rows does: where ok, V is the QP's optimum (zero
        slack) and Y its plan; other rows need piqp. Row i does not depend on the other rows.
        ``price`` (m, h d_u): linear terms added to the rows' (the tight split's price).
        """
        tpl = self.template(h)
        m, nv = V0.shape
        Pv, eye = self._box_matrices(h)
        lo_all = np.ndim(v_lo) == 2  # per-row sides (else one side for all rows: broadcast)
        hi_all = np.ndim(v_hi) == 2
        C = rows_times(np.concatenate([y0, ref], axis=1), tpl.Wc)
        if price is not None:
            C = C + price
        V = np.zeros((m, nv))
        done = np.zeros(m, dtype=bool)
        s_lo, s_hi = v_lo > V0, v_hi < V0
        rows = np.arange(m)  # rows still iterating
        for _ in range(max_iter):
            if rows.size == 0:
                break
            every = rows.size == m
            lo_r = v_lo[rows] if lo_all and not every else v_lo
            hi_r = v_hi[rows] if hi_all and not every else v_hi
            C_r = C if every else C[rows]
            act = s_lo | s_hi
            M = np.where(act[:, :, None], eye, Pv)  # active rows: v_j = bound_j
            rhs = np.where(s_lo, lo_r, np.where(s_hi, hi_r, -C_r))
            X = np.linalg.solve(M, rhs[:, :, None])[:, :, 0]
            X = np.where(s_lo, lo_r, np.where(s_hi, hi_r, X))
            grad = rows_times(X, Pv) + C_r
            low, high = ~act & (lo_r > X), ~act & (hi_r < X)
            wrong_lo, wrong_hi = s_lo & (grad < 0), s_hi & (grad > 0)
            kkt = ~(low | high | wrong_lo | wrong_hi).any(axis=1)
            V[rows[kkt]] = X[kkt]
            done[rows[kkt]] = True
            keep = ~kkt
            rows = rows[keep]
            s_lo = (low | (s_lo & ~wrong_lo))[keep]
            s_hi = (high | (s_hi & ~wrong_hi))[keep]
        Y = rows_times(y0, tpl.Phi.T) + rows_times(V, tpl.Gamma.T)
        ok = done & (y_lo <= Y).all(axis=1) & (y_hi >= Y).all(axis=1)
        STATS.fast[self.kind] += int(ok.sum())
        STATS.box[self.kind] += int(ok.sum())
        return V, Y, ok
