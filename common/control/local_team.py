"""All agents' local problems at once: the in-process simulator's vectorized twin of
:class:`~deepteams.common.control.controller.LocalRHC` (the same arithmetic row by row, so every agent's
dv is the one its own process computes, to the last bit)."""

from __future__ import annotations

import numpy as np

from deepteams.common.control.bounds import Boxes
from deepteams.common.control.controller import LocalRHC, local_rhc_factory
from deepteams.common.control.qp import QPSettings
from deepteams.common.control.rhc import FAR, RecedingHorizon, StepBounds, price_shift
from deepteams.common.model.scenario import Scenario

__all__ = ["LocalTeam"]


class LocalTeam:
    """All agents' local problems at once (the in-process simulator), with the arithmetic of
    :meth:`LocalRHC.local_action` row by row.

    Per step: every agent's unconstrained minimizer in one pass (:meth:`RecedingHorizon.\
stacked_rows`, row i bit-identical to agent i's own), its boxes built elementwise as
    :meth:`LocalRHC.step_bounds` builds them (stacked over [v; y] as LocalRHC stacks them), the
    active-set path for the rows where a bound binds, and piqp only for the agents whose minimizer
    leaves a box: those call their own :class:`LocalRHC` (made at first need), which repeats
    the same check on its row and solves. So every agent's dv is the one its process computes.
    """

    def __init__(self, scenario: Scenario, boxes: Boxes, kappa: np.ndarray,
                 settings: QPSettings = QPSettings(), price_weights: np.ndarray | None = None) -> None:
        sc = scenario
        self.make = local_rhc_factory(sc, boxes, settings, kappa=kappa, price_weights=price_weights)
        self.price_weights = price_weights if boxes.priced else None
        self.locals: dict[int, LocalRHC] = {}
        self.d_u = sc.d_u
        self.n = kappa.size
        self.kappa = kappa
        self.rhc = RecedingHorizon(
            sc.A, sc.B, sc.Q, sc.R, T=sc.T, H=sc.rhc.H, v_box=boxes.local_u, y_box=boxes.local_x,
            penalty=sc.rhc.penalty, settings=settings, templates=self.make.templates,
            what="local RHC of the team",
        )
        self.own_u: tuple[np.ndarray, np.ndarray] | None = None
        self.own_x: tuple[np.ndarray, np.ndarray] | None = None
        if boxes.own_u is not None and boxes.own_x is not None:  # OwnBox.of is elementwise
            self.own_u = boxes.own_u.of(kappa)
            self.own_x = boxes.own_x.of(kappa)
        self._stack: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.last_slack = 0.0
        self.last_fast = 0  # agents answered by the fast path at the last step
        self.keep_plans = False  # True: keep every agent's local plan (coordination rounds)
        self.last_V: np.ndarray | None = None  # (n, h d_u) dv_0..dv_{h-1} of the last step
        self.last_Y: np.ndarray | None = None  # (n, h d_x) dy_1..dy_h

    def local(self, i: int) -> LocalRHC:
        if i not in self.locals:
            self.locals[i] = self.make(i)
        return self.locals[i]

    def _stacked(self, h: int, plan: tuple[np.ndarray, np.ndarray] | None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) over [v_0..v_{h-1}; y_1..y_h], stacked as the minimizer [v*; y*] is: the
        template's boxes ((h (d_u + d_x),), for all rows), or every agent's
        :meth:`LocalRHC.step_bounds` ((n, h (d_u + d_x)), elementwise the same numbers: each
        side minus kappa_i times the plan, the same product and difference)."""
        base = self._stack.get(h)
        if base is None:  # made once per horizon length
            if self.own_u is None or self.own_x is None:
                tpl = self.rhc.template(h)
                base = (np.concatenate((tpl.v_lo, tpl.y_lo)), np.concatenate((tpl.v_hi, tpl.y_hi)))
            else:
                (ulo, uhi), (xlo, xhi) = self.own_u, self.own_x
                base = (np.ascontiguousarray(np.hstack((np.tile(ulo, (1, h)),
                                                        np.tile(np.maximum(xlo, -FAR), (1, h))))),
                        np.ascontiguousarray(np.hstack((np.tile(uhi, (1, h)),
                                                        np.tile(np.minimum(xhi, FAR), (1, h))))))
            self._stack[h] = base
        if plan is None or self.own_u is None or self.own_x is None:
            return base
        kp = self.kappa[:, None] * np.concatenate((plan[0].reshape(-1), plan[1].reshape(-1)))[None, :]
        return base[0] - kp, base[1] - kp

    def local_action(self, k: int, dx: np.ndarray, dr: np.ndarray,
            plan: tuple[np.ndarray, np.ndarray] | None = None,
            given: tuple[np.ndarray, ...] | None = None,
            price: np.ndarray | None = None) -> np.ndarray:
        """dx, dr: (n, d_x) -> dv (n, d_u): row i is LocalRHC.local_action of agent i, to the last bit.

        ``given``: (v_lo, v_hi, y_lo, y_hi), each (n, h d), this solve's local boxes instead of
        B_i - kappa_i (plan) (a coordination round, common/control/rounds.py). ``price``: the tight
        split's price (:meth:`GlobalPolicy.price`)."""
        h = self.rhc.horizon(k)
        self.last_slack = 0.0
        if h <= 0:
            self.last_fast = 0
            self.last_V = self.last_Y = None
            return np.zeros((self.n, self.d_u))
        if given is None:
            lo, hi = self._stacked(h, plan)
        else:
            lo, hi = np.hstack((given[0], given[2])), np.hstack((given[1], given[3]))
        w = self.price_weights if price is not None else None
        offset = None
        if w is not None and price is not None:
            offset = w[:, None] * price_shift(self.rhc.template(h), price)[None, :]
        VY, ok = self.rhc.stacked_rows(h, dx, dr, lo, hi, offset=offset)
        nv = h * self.d_u
        V, Y = VY[:, :nv], VY[:, nv:]
        dv = V[:, :self.d_u].copy()
        bind = np.flatnonzero(~ok)
        if bind.size:  # the active-set path for the rows where a bound binds (LocalRHC.local_action's)
            if lo.ndim == 2:
                lo_b, hi_b = lo[bind], hi[bind]
            else:
                lo_b, hi_b = lo, hi
            sub = (lo_b[..., :nv], hi_b[..., :nv], lo_b[..., nv:], hi_b[..., nv:])
            p = None if w is None or price is None else w[bind, None] * price[None, :]
            Vb, Yb, okb = self.rhc.box_rows(h, dx[bind], dr[bind], V[bind], *sub, price=p)
            dv[bind[okb]] = Vb[okb, :self.d_u]
            ok[bind[okb]] = True
            if self.keep_plans:
                V[bind[okb]], Y[bind[okb]] = Vb[okb], Yb[okb]
        self.last_fast = int(ok.sum())
        for i in np.flatnonzero(~ok):
            loc = self.local(int(i))
            mine = None if given is None else StepBounds(*(side[i] for side in given))
            dv[i] = loc.local_action(k, dx[i], dr[i], plan, mine, price)
            self.last_slack = max(self.last_slack, loc.last_slack)
            if self.keep_plans:
                assert loc.rhc.last_actions is not None and loc.rhc.last_plan is not None
                V[i], Y[i] = loc.rhc.last_actions.reshape(-1), loc.rhc.last_plan.reshape(-1)
        if self.keep_plans:
            self.last_V, self.last_Y = V, Y
        return dv
