"""The per-agent strategy: local problem + global problem, combined (Theorems 1, 2, 3).

One step of agent i reads: split x_i into dx_i = x_i - kappa_i xbar (gauge), solve the local
problem for dv_i and the global problem for vbar, apply u_i = dv_i + kappa_i vbar. With the
announced split (docs/split.md) the global problem is solved first and its plan sets the local
boxes of this step: B_i - kappa_i (vbar_tau, ybar_tau) per step of the horizon; the action is
then u_i projected on B_i (it moves by at most the QP tolerance). The same
objects serve the in-process simulator (all agents at once, vectorized where the law is linear:
common/control/local_team.py)
and the agent processes (one row each), so both compute the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.control.bounds import Boxes, make_boxes
from deepteams.common.control.gauge import Gauge, make_gauge
from deepteams.common.control.qp import QPSettings
from deepteams.common.control.rhc import (
    FAR,
    STATS,
    HorizonTemplate,
    RecedingHorizon,
    StepBounds,
    price_shift,
    rows_times,
)
from deepteams.common.control.riccati import correction_operator, corrections, riccati
from deepteams.common.errors import ProtocolError
from deepteams.common.model.scenario import Scenario

__all__ = [
    "Public", "GlobalPolicy", "LocalLQ", "LocalRHC", "AgentController", "make_gauge_for",
    "local_rhc_factory", "boxes_for",
]


@dataclass(frozen=True)
class Public:
    """The run's public parameters, computed by the cloud server from the registrations."""

    n: int
    mu: float
    alpha_bar: float
    r_bar: np.ndarray  # (d_x,)
    kappa_max: float  # max_i |alpha_i / (gamma_i mu)|: scales the global box (bounds.kappa_star)
    caps: np.ndarray | None = None  # the tight split's deep caps (bounds.team_caps), else None


def make_gauge_for(public: Public, method: str) -> Gauge:
    return make_gauge(method, public.mu, public.alpha_bar, public.r_bar)


def boxes_for(scenario: Scenario, gauge: Gauge, public: Public) -> Boxes | None:
    """The RHC boxes (None when unconstrained), from the public parameters only."""
    if scenario.constraints is None:
        return None
    kmax = public.kappa_max if gauge.method == "decomposed" else public.kappa_max * public.mu
    return make_boxes(scenario, gauge, kmax, public.caps)


class GlobalPolicy:
    """The global problem: LQ (Theorem 1) or RHC (Problem 4). ``act(k, xbar) -> vbar``."""

    def __init__(self, scenario: Scenario, gauge: Gauge, boxes: Boxes | None,
                 settings: QPSettings = QPSettings()) -> None:
        sc = scenario
        self.Qg, self.Rg = gauge.global_weights(sc.Q, sc.R, sc.Qbar, sc.Rbar)
        self.q = gauge.global_linear(sc.Q, sc.qbar)  # (T, d_x)
        self.T = sc.T
        self.d_u = sc.d_u
        self.rhc: RecedingHorizon | None = None
        if boxes is None:
            self.gains = riccati(sc.A, sc.B, self.Qg, self.Rg, sc.T)
            self.g = corrections(self.gains, self.q)
        else:
            self.rhc = RecedingHorizon(
                sc.A, sc.B, self.Qg, self.Rg, T=sc.T, H=sc.rhc.H, v_box=boxes.global_u,
                y_box=boxes.global_x, penalty=sc.rhc.penalty, settings=settings, what="global RHC",
            )

    @property
    def last_slack(self) -> float:
        return self.rhc.last_slack if self.rhc is not None else 0.0

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(vbar_0..vbar_{h-1} (h, d_u), ybar_1..ybar_h (h, d_x)) of the last RHC solve."""
        if self.rhc is None or self.rhc.last_actions is None or self.rhc.last_plan is None:
            return None
        return self.rhc.last_actions, self.rhc.last_plan

    def global_action(self, k: int, xbar: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros(self.d_u)
        if self.rhc is not None:
            return self.rhc.first_action(k, xbar, self.q)
        return self.gains.theta[k] @ xbar + self.gains.L[k] @ self.g[k + 1]

    def price(self, k: int, xbar: np.ndarray) -> np.ndarray | None:
        """The gradient (h d_u,) of the global QP's objective at its last plan, from the deep
        state xbar it was solved from: the tight split's price of the deep state (docs/split.md,
        "The price"). Zero where the plan is the unconstrained optimum; None without a plan.

        Every agent computes it from the same plan and xbar (solved or taken from the server),
        so all agents and the simulator see the same bits."""
        h = self.horizon(k)
        rhc = self.rhc
        if h <= 0 or rhc is None or rhc.last_actions is None or rhc.last_plan is None:
            return None
        tpl = rhc.template(h)
        v = rhc.last_actions.reshape(-1)
        return rhc.hessian(h) @ v + (tpl.c_y0 @ xbar - tpl.GammaT @ self.q[k + 1:k + 1 + h].reshape(-1))

    def horizon(self, k: int) -> int:
        """The number of global actions the RHC plans at step k (0: LQ, or none left)."""
        return min(self.rhc.H, self.T - 1 - k) if self.rhc is not None and k < self.T - 1 else 0

    def solution(self, k: int, vbar: np.ndarray) -> np.ndarray:
        """:meth:`act` at step k (which returned vbar) as one vector, for the cloud server's
        broadcast: [slack, vbar (d_u), then with an RHC plan vbar_0..vbar_{h-1} (h d_u),
        ybar_1..ybar_h (h d_x)]."""
        parts = [np.array([self.last_slack]), np.asarray(vbar, dtype=float).reshape(-1)]
        plan = self.plan
        if self.horizon(k) > 0 and plan is not None:
            parts += [plan[0].reshape(-1), plan[1].reshape(-1)]
        return np.concatenate(parts)

    def take(self, k: int, solution: np.ndarray, d_x: int) -> np.ndarray:
        """vbar at step k from the server's :meth:`solution` instead of solving: the same
        numbers (the same code ran on the same public parameters and deep state).
        ProtocolError when its length does not fit step k."""
        d_u, h = self.d_u, self.horizon(k)
        sol = np.asarray(solution, dtype=float).reshape(-1)
        want = 1 + d_u + h * (d_u + d_x)
        if sol.size != want:
            raise ProtocolError(f"a global solution of {sol.size} numbers for step {k}, expected {want}")
        if self.rhc is not None:
            self.rhc.last_slack = float(sol[0])
            if h > 0:  # (at the last step act plans nothing and leaves the last plan as it is)
                self.rhc.last_actions = sol[1 + d_u:1 + d_u + h * d_u].reshape(h, d_u)
                self.rhc.last_plan = sol[1 + d_u + h * d_u:].reshape(h, d_x)
        return sol[1:1 + d_u].copy()


class LocalLQ:
    """Local LQ law of Theorem 1 for many agents at once: dv = theta dx + L G dr."""

    def __init__(self, scenario: Scenario) -> None:
        sc = scenario
        self.T = sc.T
        self.gains = riccati(sc.A, sc.B, sc.Q, sc.R, sc.T)
        G = correction_operator(self.gains, sc.Q)
        # M_k = L_k G_{k+1}: the feed-forward of a constant local reference.
        self.M = np.einsum("kux,kxy->kuy", self.gains.L, G[1:]) if sc.T > 1 else np.zeros((0,))
        self.d_u = sc.d_u
        self.last_slack = 0.0

    def local_action(self, k: int, dx: np.ndarray, dr: np.ndarray) -> np.ndarray:
        """dx, dr: (m, d_x) -> dv (m, d_u)."""
        if k >= self.T - 1:
            return np.zeros((dx.shape[0], self.d_u))
        return dx @ self.gains.theta[k].T + dr @ self.M[k].T


class LocalRHC:
    """Local RHC (Problem 3) of one agent: its own piqp instances, shared matrices.

    ``kappa`` is the agent's own kappa_i: the announced split needs it for the agent's own box.
    """

    def __init__(self, scenario: Scenario, boxes: Boxes, templates: dict[int, HorizonTemplate],
                 settings: QPSettings = QPSettings(), agent: int = 0, kappa: float = 0.0,
                 price_weight: float = 0.0) -> None:
        sc = scenario
        self.T = sc.T
        self.Q = sc.Q
        self.d_u = sc.d_u
        self.rhc = RecedingHorizon(
            sc.A, sc.B, sc.Q, sc.R, T=sc.T, H=sc.rhc.H, v_box=boxes.local_u, y_box=boxes.local_x,
            penalty=sc.rhc.penalty, settings=settings, templates=templates,
            what=f"local RHC of agent {agent}",
        )
        self._dr_key = b""
        self._q = np.zeros((sc.T, sc.d_x))
        self.kappa = float(kappa)
        self.price_weight = float(price_weight) if boxes.priced else 0.0  # alpha_i / gamma_i
        self.own_u: tuple[np.ndarray, np.ndarray] | None = None
        self.own_x: tuple[np.ndarray, np.ndarray] | None = None
        if boxes.own_u is not None and boxes.own_x is not None:
            self.own_u = boxes.own_u.of(self.kappa)
            self.own_x = boxes.own_x.of(self.kappa)
        self._tiles: dict[int, tuple[np.ndarray, ...]] = {}
        self._stacked: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def last_slack(self) -> float:
        return self.rhc.last_slack

    def _own_tiles(self, h: int) -> tuple[np.ndarray, ...]:
        """The own boxes stacked over a horizon of h steps (state sides finite), made once."""
        tiles = self._tiles.get(h)
        if tiles is None:
            assert self.own_u is not None and self.own_x is not None
            (ulo, uhi), (xlo, xhi) = self.own_u, self.own_x
            tiles = self._tiles[h] = (np.tile(ulo, h), np.tile(uhi, h), np.tile(np.maximum(xlo, -FAR), h),
                                      np.tile(np.minimum(xhi, FAR), h))
        return tiles

    def _stacked_sides(self, h: int, tpl: HorizonTemplate,
                       plan: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) over [v_0..v_{h-1}; y_1..y_h]: :meth:`step_bounds`' sides (or the
        template's), elementwise the same numbers, stacked as the minimizer [v*; y*] is."""
        base = self._stacked.get(h)
        if base is None:
            if self.own_u is None or self.own_x is None:
                base = (np.concatenate((tpl.v_lo, tpl.y_lo)), np.concatenate((tpl.v_hi, tpl.y_hi)))
            else:
                ulo_t, uhi_t, xlo_t, xhi_t = self._own_tiles(h)
                base = (np.concatenate((ulo_t, xlo_t)), np.concatenate((uhi_t, xhi_t)))
            self._stacked[h] = base
        if plan is None or self.own_u is None or self.own_x is None:
            return base
        kp = self.kappa * np.concatenate((plan[0].reshape(-1), plan[1].reshape(-1)))
        return base[0] - kp, base[1] - kp

    def step_bounds(self, k: int, plan: tuple[np.ndarray, np.ndarray] | None) -> StepBounds | None:
        """The announced local boxes B_i - kappa_i (plan) over this step's horizon (else None).

        ``plan`` = (vbar (h, d_u), ybar (h, d_x)) of the global problem at this step; None (no
        horizon left, or an unconstrained global) stands for a zero plan.
        """
        if self.own_u is None or self.own_x is None:
            return None
        h = self.rhc.horizon(k)
        if h <= 0:
            return None
        ulo_t, uhi_t, xlo_t, xhi_t = self._own_tiles(h)
        if plan is None:
            return StepBounds(v_lo=ulo_t, v_hi=uhi_t, y_lo=xlo_t, y_hi=xhi_t)
        kv = self.kappa * plan[0].reshape(-1)
        ky = self.kappa * plan[1].reshape(-1)
        return StepBounds(v_lo=ulo_t - kv, v_hi=uhi_t - kv, y_lo=xlo_t - ky, y_hi=xhi_t - ky)

    def local_action(self, k: int, dx: np.ndarray, dr: np.ndarray,
            plan: tuple[np.ndarray, np.ndarray] | None = None,
            given: StepBounds | None = None, price: np.ndarray | None = None) -> np.ndarray:
        """dx, dr: (d_x,) -> dv (d_u,); ``plan``: the global plan (announced split only).
        ``given``: this solve's local boxes instead of B_i - kappa_i (plan) (a coordination
        round, common/control/rounds.py). ``price``: :meth:`GlobalPolicy.price` (tight split), added
        to the objective as alpha_i / gamma_i times price' dv.

        First the exact fast path (common/control/rhc.py): the unconstrained minimizer, the product of
        one row of :meth:`RecedingHorizon.unconstrained_rows` (the in-process simulator computes
        all agents' rows at once, to the same bits), checked against the boxes; then the
        active-set path; piqp only when neither holds.
        """
        h = self.rhc.horizon(k)
        if h <= 0:
            return self.rhc.first_action(k, dx, self._q)  # u_T = 0
        tpl = self.rhc.template(h)
        rhc = self.rhc
        # The minimizer [v*; y*] of one row (RecedingHorizon.unconstrained_rows' product) and
        # its check against the boxes stacked the same way: the same comparisons, fewer calls.
        VY = rows_times(np.concatenate((dx, dr))[None, :], tpl.W)[0]
        mine = None  # this agent's linear term
        if price is not None and self.price_weight != 0.0:
            VY = VY + self.price_weight * price_shift(tpl, price)
            mine = self.price_weight * price
        if given is None:
            lo, hi = self._stacked_sides(h, tpl, plan)
        else:
            lo, hi = np.concatenate((given.v_lo, given.y_lo)), np.concatenate((given.v_hi, given.y_hi))
        if (lo <= VY).all() and (hi >= VY).all():
            STATS.fast[rhc.kind] += 1
            nv = tpl.v_lo.size
            rhc.last_slack, rhc.last_plan = 0.0, VY[nv:].reshape(h, -1)
            rhc.last_actions = VY[:nv].reshape(h, -1)
            return VY[:self.d_u].copy()
        bounds = self.step_bounds(k, plan) if given is None else given
        if bounds is None:
            sides = (tpl.v_lo, tpl.v_hi, tpl.y_lo, tpl.y_hi)
        else:
            sides = (bounds.v_lo, bounds.v_hi, bounds.y_lo, bounds.y_hi)
        V = VY[None, :tpl.v_lo.size]
        # A bound binds: the active-set path, on this row alone.
        V, Y, ok = self.rhc.box_rows(h, dx[None, :], dr[None, :], V, *sides,
                                     price=None if mine is None else mine[None, :])
        if ok[0]:
            rhc.last_slack, rhc.last_plan = 0.0, Y[0].reshape(h, -1)
            rhc.last_actions = V[0].reshape(h, -1)
            return V[0, :self.d_u].copy()
        key = dr.tobytes()
        if key != self._dr_key:  # the linear terms of a constant reference, built once
            self._q = np.tile(self.Q @ dr, (self.T, 1))
            self._dr_key = key
        if bounds is None and mine is None:
            return self.rhc.first_action(k, dx, self._q, try_fast=False)
        return self.rhc.first_action(k, dx, self._q, bounds, try_fast=False, price=mine)

    def project(self, u: np.ndarray) -> np.ndarray:
        """u on the agent's own action box (announced split; the identity otherwise)."""
        if self.own_u is None:
            return u
        return np.minimum(np.maximum(u, self.own_u[0]), self.own_u[1])


def local_rhc_factory(scenario: Scenario, boxes: Boxes, settings: QPSettings = QPSettings(),
                      kappa: np.ndarray | None = None, price_weights: np.ndarray | None = None):
    """A function agent -> LocalRHC sharing one set of horizon templates.

    ``kappa`` (n,): the agents' kappa_i, needed by the announced split (own boxes);
    ``price_weights`` (n,): alpha_i / gamma_i, the weights of the tight split's price.
    """
    templates: dict[int, HorizonTemplate] = {}
    if boxes.announced and kappa is None:
        raise ValueError("the announced split needs every agent's kappa_i")

    def make(agent: int) -> LocalRHC:
        k = 0.0 if kappa is None else float(kappa[agent])
        w = 0.0 if price_weights is None else float(price_weights[agent])
        return LocalRHC(scenario, boxes, templates, settings, agent, kappa=k, price_weight=w)

    make.templates = templates  # type: ignore[attr-defined]  # the shared dict, for LocalTeam
    return make


class AgentController:
    """Everything agent i computes per step, from its private data and the public parameters."""

    def __init__(self, scenario: Scenario, public: Public, method: str, alpha: float,
                 gamma: float, r: np.ndarray, agent: int = 0,
                 templates: dict[int, HorizonTemplate] | None = None,
                 settings: QPSettings = QPSettings()) -> None:
        gauge = make_gauge_for(public, method)
        boxes = boxes_for(scenario, gauge, public)
        self.kappa = float(gauge.kappa(alpha, gamma))
        self.dr = np.asarray(r, float) - self.kappa * public.r_bar
        self.glob = GlobalPolicy(scenario, gauge, boxes, settings)
        if boxes is None:
            self.local: LocalLQ | LocalRHC = LocalLQ(scenario)
        else:
            self.local = LocalRHC(scenario, boxes, templates if templates is not None else {},
                                  settings, agent, kappa=self.kappa,
                                  price_weight=float(alpha) / float(gamma))
        self.last_global = np.zeros(scenario.d_u)

    @property
    def last_slack(self) -> float:
        return max(self.glob.last_slack, self.local.last_slack)

    def agent_action(self, k: int, x: np.ndarray, xbar: np.ndarray,
            solution: np.ndarray | None = None) -> np.ndarray:
        """u_i at step k from the own state x (d_x,) and the deep state xbar (d_x,).

        ``solution``: the global problem's solution at this step as the cloud server broadcast
        it (:meth:`GlobalPolicy.solution`); None: solve it here, as in the paper."""
        vbar = self.glob.global_action(k, xbar) if solution is None else self.glob.take(k, solution, x.size)
        self.last_global = vbar
        dx = x - self.kappa * xbar
        if isinstance(self.local, LocalLQ):
            dv = self.local.local_action(k, dx[None, :], self.dr[None, :])[0]
        else:
            price = self.glob.price(k, xbar) if self.local.price_weight != 0.0 else None
            dv = self.local.local_action(k, dx, self.dr, self.glob.plan, price=price)
            return self.local.project(dv + self.kappa * vbar)
        return dv + self.kappa * vbar
