"""The controllers of the sub-populations (Section 4A): global and local laws, the oracle.

:class:`PopulationLQ` / :class:`PopulationRHC` are the decomposed laws over all agents (one local
Riccati or QP per agent, shared templates per population, one global problem over the stacked
active deep states); :class:`PopulationAgentController` is agent i's share, from its private data
and the public parameters only; :class:`JointPopulationLQ` is the centralized oracle. The model,
its parsing, its public parameters and its cost are in common/model/populations.py, the derivation in
its docstring and in docs/generalizations.md; the receding horizon's boxes in
common/model/population_boxes.py.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.linalg

from deepteams.common.control.centralized import CentralizedRHC, Group
from deepteams.common.control.qp import QPSettings
from deepteams.common.control.rhc import FAR, HorizonTemplate, RecedingHorizon, StepBounds
from deepteams.common.control.riccati import correction_operator, corrections, riccati
from deepteams.common.control.rounds import next_boxes
from deepteams.common.errors import ConfigError, DimensionError
from deepteams.common.model.noise import team_noise
from deepteams.common.model.population_boxes import (
    OwnSteps,
    PopulationBoxes,
    check_announced,
    deep_shares,
    population_boxes,
    public_boxes,
)
from deepteams.common.model.populations import (
    METHODS,
    Population,
    PopulationModel,
    PopulationPublic,
    global_terms,
    parse_populations,
    population_cost,
    population_public,
    population_violation,
)
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.results import Result

__all__ = ["PopulationBoxes", "population_boxes", "public_boxes", "deep_shares", "check_announced",
           "PopulationGlobal", "PopulationLQ", "PopulationRHC", "PopulationAgentController",
           "JointPopulationLQ", "centralized_rhc", "simulate_populations"]


class PopulationGlobal:
    """The global problem over the stacked active deep states X (S' d_x,): LQ, or RHC with boxes.

    Built from the public parameters only. ``act(k, X) -> vbar`` (S' d_u,).
    """

    def __init__(self, sc: Scenario, pops: tuple[Population, ...], public: PopulationPublic,
                 boxes: PopulationBoxes | None, settings: QPSettings = QPSettings()) -> None:
        self.Qg, self.Rg, self.qg, self.Ag, self.Bg = global_terms(sc, pops, public)
        self.T = sc.T
        self.rhc: RecedingHorizon | None = None
        if boxes is None:
            self.gains = riccati(self.Ag, self.Bg, self.Qg, self.Rg, sc.T)
            self.g = corrections(self.gains, self.qg)
        else:
            self.rhc = RecedingHorizon(self.Ag, self.Bg, self.Qg, self.Rg, T=sc.T, H=sc.rhc.H,
                                       v_box=boxes.global_u, y_box=boxes.global_x,
                                       penalty=sc.rhc.penalty, settings=settings,
                                       what="global RHC of the populations")

    @property
    def last_slack(self) -> float:
        return self.rhc.last_slack if self.rhc is not None else 0.0

    @property
    def plan(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(vbar plan (h, S' d_u), ybar plan (h, S' d_x)) of the last RHC solve."""
        if self.rhc is None:
            return None, None
        return self.rhc.last_actions, self.rhc.last_plan

    def global_action(self, k: int, X: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros(self.Bg.shape[1])
        if self.rhc is not None:
            return self.rhc.first_action(k, X, self.qg)
        return self.gains.theta[k] @ X + self.gains.L[k] @ self.g[k + 1]

    def price(self, k: int, X: np.ndarray, slot: int, d_u: int) -> np.ndarray | None:
        """Block ``slot`` (population s's deep action) of the gradient of the global QP at its
        last plan, (h d_u,): the tight split's price for the agents of s (docs/split.md)."""
        rhc = self.rhc
        h = min(rhc.H, self.T - 1 - k) if rhc is not None else 0
        if rhc is None or h <= 0 or slot < 0 or rhc.last_actions is None:
            return None
        tpl = rhc.template(h)
        g = rhc.hessian(h) @ rhc.last_actions.reshape(-1) + (
            tpl.c_y0 @ X - tpl.GammaT @ self.qg[k + 1:k + 1 + h].reshape(-1))
        return np.ascontiguousarray(g.reshape(h, -1, d_u)[:, slot, :].reshape(-1))


def _local_lq(p: Population, T: int) -> tuple[np.ndarray, np.ndarray]:
    """(theta_k, M_k = L_k G_{k+1}) of the local LQ of population p: dv = theta dx + M dr."""
    gains = riccati(p.A, p.B, p.Q, p.R, T)
    G = correction_operator(gains, p.Q)
    d_x, d_u = p.B.shape
    M = np.einsum("kux,kxy->kuy", gains.L, G[1:]) if T > 1 else np.zeros((0, d_u, d_x))
    return gains.theta, M


class _Split:
    """What the decomposed controllers share: the gauge and the reference split."""

    def __init__(self, sc: Scenario, model: PopulationModel) -> None:
        self.sc, self.model = sc, model
        self.public = population_public(model, model.alpha, model.gamma, sc.r)
        self.rbar = self.public.rbar  # (S, d_x)
        self.dr = sc.r - model.kappa[:, None] * self.rbar[model.of]

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stacked active deep states (S' d_x,), deviations dx (n, d_x))."""
        m = self.model
        xs = m.deep(x)
        return xs[m.active].reshape(-1), x - m.kappa[:, None] * xs[m.of]

    def combine(self, dv: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        """u_i = dv_i + kappa_i vbar_{s(i)}."""
        m = self.model
        full = np.zeros((m.S, self.sc.d_u))
        full[m.active] = vbar.reshape(m.active.size, -1)
        return dv + m.kappa[:, None] * full[m.of]


class PopulationLQ(_Split):
    """Decomposed optimal law (unconstrained): S local Riccati equations and one global one."""

    def __init__(self, sc: Scenario, model: PopulationModel) -> None:
        super().__init__(sc, model)
        self.glob = PopulationGlobal(sc, model.pops, self.public, None)
        self.local = [_local_lq(p, sc.T) for p in model.pops]

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        sc, m = self.sc, self.model
        if k >= sc.T - 1:
            return np.zeros((sc.n, sc.d_u))
        X, dx = self.split(x)
        vbar = self.glob.global_action(k, X)
        dv = np.empty((sc.n, sc.d_u))
        for p, (theta, M) in zip(m.pops, self.local, strict=True):
            i = p.members
            dv[i] = dx[i] @ theta[k].T + self.dr[i] @ M[k].T
        return self.combine(dv, vbar)


class PopulationRHC(_Split):
    """Decomposed RHC: one local QP per agent (templates shared in a population), one global QP."""

    def __init__(self, sc: Scenario, model: PopulationModel, settings: QPSettings = QPSettings()) -> None:
        super().__init__(sc, model)
        self.boxes = public_boxes(sc, self.public)
        bx = self.boxes
        if bx.announced:
            check_announced(sc, model, bx)
        self.glob = PopulationGlobal(sc, model.pops, self.public, bx, settings)
        self.local: list[RecedingHorizon] = [None] * sc.n  # type: ignore[list-item]
        self.own: list[OwnSteps | None] = [None] * sc.n
        self.slots = slots = {int(s): j for j, s in enumerate(model.active)}
        self.q_local = np.empty((sc.n, sc.d_x))
        for s, p in enumerate(model.pops):
            templates: dict[int, HorizonTemplate] = {}
            for i in p.members:
                self.local[i] = RecedingHorizon(
                    p.A, p.B, p.Q, p.R, T=sc.T, H=sc.rhc.H, v_box=bx.local_u, y_box=bx.local_x,
                    penalty=sc.rhc.penalty, settings=settings, templates=templates,
                    what=f"local RHC of agent {i} ({p.name})")
                self.q_local[i] = p.Q @ self.dr[i]
                if bx.announced:
                    self.own[i] = OwnSteps(bx, s, float(model.kappa[i]), slots.get(s, -1),
                                            sc.d_u, sc.d_x)
        self.last_slack = 0.0

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        sc = self.sc
        if k >= sc.T - 1:
            self.last_slack = 0.0
            return np.zeros((sc.n, sc.d_u))
        X, dx = self.split(x)
        vbar = self.glob.global_action(k, X)
        actions, plan = self.glob.plan
        m = self.model
        prices = {}
        if self.boxes.priced:
            prices = {s: self.glob.price(k, X, j, sc.d_u) for s, j in self.slots.items()}
        dv = np.empty((sc.n, sc.d_u))
        for i, loc in enumerate(self.local):
            q = np.broadcast_to(self.q_local[i], (sc.T, sc.d_x))
            own = self.own[i]
            if own is None:
                dv[i] = loc.first_action(k, dx[i], q)
            else:
                g = prices.get(int(m.of[i]))
                dv[i] = loc.first_action(k, dx[i], q, own.bounds(loc.horizon(k), actions, plan),
                                price=None if g is None else (m.alpha[i] / m.gamma[i]) * g)
        box_u = None
        h = self.local[0].horizon(k)
        if sc.rhc.rounds and self.boxes.announced and actions is not None and plan is not None and h > 0:
            dv, box_u = self._coordinate(k, dx, actions, plan, prices, h)
        self.last_slack = max([self.glob.last_slack] + [loc.last_slack for loc in self.local])
        u = self.combine(dv, vbar)
        if box_u is not None:  # the last round's action boxes (Lemma R)
            u = np.minimum(np.maximum(u, box_u[0]), box_u[1])
        elif self.boxes.announced:
            for i, own in enumerate(self.own):
                u[i] = own.project(u[i])  # type: ignore[union-attr]
        return u

    def _coordinate(self, k: int, dx: np.ndarray, actions: np.ndarray, plan: np.ndarray,
                    prices: dict, h: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """``rhc.rounds`` coordination rounds (common/control/rounds.py) over all agents: the deep gain
        of the sums is the number of active populations (each population's is 1)."""
        sc, m = self.sc, self.model
        c = sc.constraints
        assert c is not None
        d_u, d_x = sc.d_u, sc.d_x
        # Each agent's share of the global plan: its population's block (0 without deep state).
        kv, ky = np.zeros((sc.n, h * d_u)), np.zeros((sc.n, h * d_x))
        for s, j in self.slots.items():
            i = m.pops[s].members
            kv[i] = actions[:h, j * d_u:(j + 1) * d_u].reshape(-1)[None, :]
            ky[i] = plan[:h, j * d_x:(j + 1) * d_x].reshape(-1)[None, :]
        kap = m.kappa[:, None]
        tile = [np.tile(side, h) for side in (c.u_min, c.u_max, c.ubar_min, c.ubar_max,
                                              c.x_min, c.x_max, c.xbar_min, c.xbar_max)]
        gain = float(len(self.slots))
        dv = np.empty((sc.n, d_u))
        bv: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
        for _ in range(sc.rhc.rounds):
            Zv = np.stack([loc.last_actions.reshape(-1) for loc in self.local]) + kap * kv  # type: ignore[union-attr]
            Zy = np.stack([loc.last_plan.reshape(-1) for loc in self.local]) + kap * ky  # type: ignore[union-attr]
            bv = next_boxes(m.alpha, m.kappa, Zv, *tile[:4], gain)
            by = next_boxes(m.alpha, m.kappa, Zy, *tile[4:], gain)
            for i, loc in enumerate(self.local):
                g = prices.get(int(m.of[i]))
                given = StepBounds(v_lo=bv[0][i] - kap[i] * kv[i], v_hi=bv[1][i] - kap[i] * kv[i],
                                   y_lo=np.maximum(by[0][i] - kap[i] * ky[i], -FAR),
                                   y_hi=np.minimum(by[1][i] - kap[i] * ky[i], FAR))
                q = np.broadcast_to(self.q_local[i], (sc.T, d_x))
                dv[i] = loc.first_action(k, dx[i], q, given,
                                price=None if g is None else (m.alpha[i] / m.gamma[i]) * g)
        return dv, (bv[0][:, :d_u], bv[1][:, :d_u])


class PopulationAgentController:
    """Agent i's share of :class:`PopulationLQ` / :class:`PopulationRHC`: ``act(k, x_i, X) -> u_i``.

    From its private (alpha_i, gamma_i, r_i), the public parameters and the S sub-population
    deep states X (S, d_x) only; of ``model`` it reads the partition and the matrices
    (A_s, B_s, Q_s, R_s), which are in the scenario file. Same arithmetic as the vectorized
    controllers, row by row.
    """

    def __init__(self, sc: Scenario, model: PopulationModel, public: PopulationPublic, agent: int,
                 alpha: float, gamma: float, r: np.ndarray,
                 templates: dict[int, HorizonTemplate] | None = None,
                 settings: QPSettings = QPSettings()) -> None:
        if public.S != model.S:
            raise DimensionError("populations", (model.S,), (public.S,))
        self.T, self.d_u = sc.T, sc.d_u
        self.s = s = int(model.of[agent])
        p = model.pops[s]
        self.kappa = public.kappa(s, alpha, gamma)
        self.dr = np.asarray(r, dtype=float) - self.kappa * public.rbar[s]
        self.active = public.active
        slot = np.flatnonzero(self.active == s)
        self.slot = int(slot[0]) if slot.size else -1  # block of vbar_s in the global action
        boxes = public_boxes(sc, public) if sc.constraints is not None else None
        self.glob = PopulationGlobal(sc, model.pops, public, boxes, settings)
        self.rhc: RecedingHorizon | None = None
        if boxes is None:
            self.theta, self.M = _local_lq(p, sc.T)
        else:
            self.rhc = RecedingHorizon(
                p.A, p.B, p.Q, p.R, T=sc.T, H=sc.rhc.H, v_box=boxes.local_u, y_box=boxes.local_x,
                penalty=sc.rhc.penalty, settings=settings,
                templates=templates if templates is not None else {},
                what=f"local RHC of agent {agent} ({p.name})")
            self.q_local = np.broadcast_to(p.Q @ self.dr, (sc.T, sc.d_x))
        self.own = (OwnSteps(boxes, s, self.kappa, self.slot, sc.d_u, sc.d_x)
                    if boxes is not None and boxes.announced else None)
        self.priced = boxes is not None and boxes.priced
        self.price_weight = float(alpha) / float(gamma)  # alpha_i / gamma_i
        self.last_slack = 0.0
        self.last_global = np.zeros(sc.d_u)
        self.last_vbar = np.zeros(self.active.size * sc.d_u)  # every population's global action

    def agent_action(self, k: int, x: np.ndarray, X: np.ndarray) -> np.ndarray:
        """u_i at step k from the own state x (d_x,) and the deep states X (S, d_x)."""
        if k >= self.T - 1:
            self.last_slack = 0.0
            return np.zeros(self.d_u)
        vbar = self.glob.global_action(k, X[self.active].reshape(-1))
        self.last_vbar = vbar
        dx = x - self.kappa * X[self.s]
        if self.rhc is None:
            dv = (dx[None, :] @ self.theta[k].T + self.dr[None, :] @ self.M[k].T)[0]
        elif self.own is None:
            dv = self.rhc.first_action(k, dx, self.q_local)
            self.last_slack = max(self.glob.last_slack, self.rhc.last_slack)
        else:  # the announced split: the rest of the own box, given the global plan
            actions, plan = self.glob.plan
            g = self.glob.price(k, X[self.active].reshape(-1), self.slot, self.d_u) if self.priced else None
            box = self.own.bounds(self.rhc.horizon(k), actions, plan)
            dv = self.rhc.first_action(k, dx, self.q_local, box,
                                       price=None if g is None else self.price_weight * g)
            self.last_slack = max(self.glob.last_slack, self.rhc.last_slack)
        mine = vbar.reshape(self.active.size, -1)[self.slot] if self.slot >= 0 else np.zeros(self.d_u)
        self.last_global = mine
        if self.own is not None:
            return self.own.project(dv + self.kappa * mine)
        return dv + self.kappa * mine


def centralized_rhc(sc: Scenario, model: PopulationModel,
                    settings: QPSettings = QPSettings(eps_abs=1e-9, eps_rel=1e-9)) -> CentralizedRHC:
    """The oracle of the constrained case: Problem 2 over the joint state, each agent with its
    population's (A_s, B_s, Q_s, R_s), no gauge and no split (common/control/centralized.py)."""
    groups = tuple(Group(p.members, p.A, p.B, p.Q, p.R) for p in model.pops)
    return CentralizedRHC(sc, settings, groups=groups, alpha=model.alpha, gamma=model.gamma)


class JointPopulationLQ:
    """The oracle: one Riccati recursion over the joint state (n d_x), no gauge."""

    def __init__(self, sc: Scenario, model: PopulationModel) -> None:
        n = sc.n
        C = model.alpha[None, :] / n
        pops = [model.pops[s] for s in model.of]
        A = scipy.linalg.block_diag(*[p.A for p in pops])
        B = scipy.linalg.block_diag(*[p.B for p in pops])
        w = model.gamma / n
        CC = C.T @ C
        Qj = scipy.linalg.block_diag(*[wi * p.Q for wi, p in zip(w, pops, strict=True)])
        Rj = scipy.linalg.block_diag(*[wi * p.R for wi, p in zip(w, pops, strict=True)])
        Qj, Rj = Qj + np.kron(CC, sc.Qbar), Rj + np.kron(CC, sc.Rbar)
        local = np.concatenate([wi * p.Q @ ri for wi, p, ri in zip(w, pops, sc.r, strict=True)])
        q = local[None, :] + np.kron(C, sc.qbar).reshape(sc.T, -1)
        self.gains = riccati(A, B, 0.5 * (Qj + Qj.T), 0.5 * (Rj + Rj.T), sc.T)
        self.g = corrections(self.gains, q)
        self.T, self.n, self.d_u = sc.T, n, sc.d_u

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros((self.n, self.d_u))
        return (self.gains.theta[k] @ x.reshape(-1) + self.gains.L[k] @ self.g[k + 1]).reshape(self.n, -1)


def simulate_populations(sc: Scenario, method: str = "decomposed",
                         settings: QPSettings = QPSettings()) -> Result:
    """Run a scenario with ``[[populations]]``: decomposed (LQ or RHC) or centralized (joint LQ,
    or with constraints the joint RHC of :func:`centralized_rhc`)."""
    if method not in METHODS:
        raise ConfigError("method", f"expected {' or '.join(METHODS)} with populations, found {method!r}")
    t0 = time.perf_counter()
    model = parse_populations(sc)
    n, T = sc.n, sc.T
    if method == "centralized":
        ctrl: Any = JointPopulationLQ(sc, model) if sc.constraints is None else centralized_rhc(sc, model)
    else:
        ctrl = PopulationLQ(sc, model) if sc.constraints is None else PopulationRHC(sc, model, settings)
    x = np.empty((T, n, sc.d_x))
    u = np.zeros((T, n, sc.d_u))
    w = team_noise(sc.seed, n, T, sc.d_x, sc.noise_std)
    x[0] = sc.x0
    max_slack = 0.0
    for k in range(T):
        u[k] = ctrl.team_action(k, x[k])
        max_slack = max(max_slack, getattr(ctrl, "last_slack", 0.0))
        if k < T - 1:
            for p in model.pops:
                i = p.members
                x[k + 1, i] = x[k, i] @ p.A.T + u[k, i] @ p.B.T + w[k, i]
    xbar = np.einsum("i,tid->td", model.alpha, x) / n
    return Result(
        method=method, x=x, u=u, xbar=xbar, cost=population_cost(sc, model, x, u),
        max_violation=population_violation(sc, model, x, u), wall_s=time.perf_counter() - t0,
        max_slack=max_slack,
        extra={"populations": model.S, "global_size": int(model.active.size * sc.d_x)},
    )
