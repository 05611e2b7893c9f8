"""The controllers of the sub-populations (Section 4A): boxes, global and local laws, the oracle.

:class:`PopulationLQ` / :class:`PopulationRHC` are the decomposed laws over all agents (one local
Riccati or QP per agent, shared templates per population, one global problem over the stacked
active deep states); :class:`PopulationAgentController` is agent i's share, from its private data
and the public parameters only; :class:`JointPopulationLQ` is the centralized oracle. The model,
its parsing, its public parameters and its cost are in common/populations.py, the derivation in
its docstring and in docs/generalizations.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from deepteams.common.bounds import ANNOUNCED, OwnBox
from deepteams.common.errors import ConfigError, DimensionError
from deepteams.common.noise import team_noise
from deepteams.common.populations import (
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
from deepteams.common.qp import QPSettings
from deepteams.common.results import Result
from deepteams.common.rhc import FAR, HorizonTemplate, RecedingHorizon, StepBounds
from deepteams.common.riccati import correction_operator, corrections, riccati
from deepteams.common.scenario import Scenario

__all__ = ["PopulationBoxes", "population_boxes", "public_boxes", "deep_shares", "check_announced",
           "PopulationGlobal", "PopulationLQ", "PopulationRHC", "PopulationAgentController",
           "JointPopulationLQ", "simulate_populations"]


@dataclass(frozen=True)
class PopulationBoxes:
    """RHC boxes: one local box (every agent) and the stacked global boxes of the active xbar_s.

    With the announced split (docs/split.md, "Sub-populations") ``own_x``/``own_u`` hold one
    :class:`OwnBox` per population, whose deep part is the population's share w_s of the deep
    box; agent i's own box is ``own_u[s(i)].of(kappa_i)``, and its local boxes are per step,
    B_i - kappa_i (vbar_s, ybar_s) of the global plan. ``local_x``/``local_u`` are then only the
    templates' row pattern (a side is finite there wherever some agent's own box is finite).
    """

    local_x: tuple[np.ndarray, np.ndarray]
    local_u: tuple[np.ndarray, np.ndarray]
    global_x: tuple[np.ndarray, np.ndarray]  # (S' d_x,)
    global_u: tuple[np.ndarray, np.ndarray]  # (S' d_u,)
    own_x: tuple[OwnBox, ...] | None = None  # (S,)
    own_u: tuple[OwnBox, ...] | None = None

    @property
    def announced(self) -> bool:
        return self.own_u is not None


def _mul(k: np.ndarray | float, v: np.ndarray) -> np.ndarray:
    """k * v with 0 * inf = 0 (interval arithmetic)."""
    with np.errstate(invalid="ignore"):
        out = np.multiply(k, v)
    return np.where(np.asarray(k) == 0, 0.0, out)


def _interval(k: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = _mul(k, lo), _mul(k, hi)
    return np.minimum(a, b), np.maximum(a, b)


def population_boxes(sc: Scenario, model: PopulationModel) -> PopulationBoxes:
    """The generalization of Theorems 2/3 (module docstring), checked by interval arithmetic."""
    return public_boxes(sc, population_public(model, model.alpha, model.gamma, sc.r))


def public_boxes(sc: Scenario, public: PopulationPublic) -> PopulationBoxes:
    """:func:`population_boxes` from the public parameters only (what each agent computes).

    The interval check covers every agent: in N_s, kappa_i [lo_s, hi_s] is extreme at
    kappa_min_s or kappa_max_s; the deep state's local part (1/n) sum_i alpha_i [l, h] (l <= 0 <= h)
    is [l a+ + h a-, h a+ + l a-] with a+- the factor sums.
    """
    c = sc.constraints
    if c is None:
        raise ConfigError("constraints", "the receding-horizon version needs a [constraints] table")
    if sc.rhc.bounds == ANNOUNCED:
        return _announced_boxes(sc, public)
    lam = sc.rhc.lam
    act = public.active
    pi = np.array([1.0 / public.kappa_abs[s] for s in act])
    scale = lam * public.alpha_abs + (1.0 - lam) * pi.sum()
    symmetric = sc.rhc.bounds == "theorem3"
    if not symmetric and public.alpha_neg < 0:
        raise ConfigError("rhc.bounds", "theorem2 needs alpha_i >= 0 in every population; use theorem3")
    out = {}
    for var, lo, hi, lo_bar, hi_bar in (("x", c.x_min, c.x_max, c.xbar_min, c.xbar_max),
                                        ("u", c.u_min, c.u_max, c.ubar_min, c.ubar_max)):
        b_lo, b_hi = np.maximum(lo, lo_bar / scale), np.minimum(hi, hi_bar / scale)
        if symmetric:
            m = np.minimum(b_hi, -b_lo)
            b_lo, b_hi = -m, m
        if (b_lo > 0).any() or (b_hi < 0).any():
            raise ConfigError("constraints", f"the {var} and {var}bar boxes must contain the origin")
        local = (_mul(lam, b_lo), _mul(lam, b_hi))
        glob = (np.concatenate([_mul((1 - lam) * p, b_lo) for p in pi]),
                np.concatenate([_mul((1 - lam) * p, b_hi) for p in pi]))
        # Interval check: every agent, and the deep state sum_s [(1/n) sum alpha_i dy_i + ybar_s].
        d = lo.size
        g_lo, g_hi = glob[0].reshape(act.size, d), glob[1].reshape(act.size, d)
        lo1, hi1 = _interval(public.kappa_min[act][:, None], g_lo, g_hi)
        lo2, hi2 = _interval(public.kappa_max[act][:, None], g_lo, g_hi)
        k_lo, k_hi = np.minimum(lo1, lo2), np.maximum(hi1, hi2)
        a_lo = _mul(public.alpha_pos, local[0]) + _mul(public.alpha_neg, local[1])
        a_hi = _mul(public.alpha_pos, local[1]) + _mul(public.alpha_neg, local[0])
        dev = [
            (local[0][None] + k_lo, lo[None], False, f"{var}_min"),
            (local[1][None] + k_hi, hi[None], True, f"{var}_max"),
            ((a_lo + g_lo.sum(0))[None], lo_bar[None], False, f"{var}bar_min"),
            ((a_hi + g_hi.sum(0))[None], hi_bar[None], True, f"{var}bar_max"),
        ]
        for found, limit, upper, key in dev:
            tol = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(limit), limit, 0.0)))
            with np.errstate(invalid="ignore"):
                bad = found > limit + tol if upper else found < limit - tol
            if bad.any():
                raise ConfigError("rhc.bounds", f"the population boxes do not guarantee constraints.{key}")
        out[var] = (local, glob)
    return PopulationBoxes(local_x=out["x"][0], local_u=out["u"][0], global_x=out["x"][1],
                           global_u=out["u"][1])


def deep_shares(public: PopulationPublic) -> np.ndarray:
    """w_s (S,): each population's share of the deep box, w_s = pi_s / sum_t pi_t, pi_s = 1 / max_{N_s}
    |kappa_i| on the active populations, 0 elsewhere; the w_s are > 0 there and sum to 1.

    Public (kappa_min_s, kappa_max_s), so every agent computes the same bits. With this choice the
    global box of population s is (1/kappa_abs_s) ([-m, m] n c D) with the same c = 1 / sum pi
    for every s: no population's global part is favoured (docs/split.md).
    """
    act = public.active
    w = np.zeros(public.S)
    pi = 1.0 / public.kappa_abs[act]
    w[act] = pi / pi.sum()
    return w


def _announced_boxes(sc: Scenario, public: PopulationPublic) -> PopulationBoxes:
    """The announced split for sub-populations (docs/split.md, "Sub-populations"), public data only.

    Own box of agent i in N_s: B_i = [lo, hi] n kappa_i w_s [lobar, hibar]. Global box of xbar_s:
    G_s = (1 - lambda) ([-m / kappa_abs_s, m / kappa_abs_s] n w_s [lobar, hibar]), m = min(hi, -lo).
    Checked here on the public extremes kappa_min_s, kappa_max_s (Lemma 2': kappa G_s in the own
    box is linear in kappa); :func:`check_announced` checks Lemma 1' on the team's own factors.
    """
    c = sc.constraints
    lam = sc.rhc.lam
    act = public.active
    w = deep_shares(public)
    kabs = public.kappa_abs
    out: dict[str, tuple] = {}
    for var, lo, hi, lo_bar, hi_bar in (("x", c.x_min, c.x_max, c.xbar_min, c.xbar_max),
                                        ("u", c.u_min, c.u_max, c.ubar_min, c.ubar_max)):
        if (lo > 0).any() or (hi < 0).any() or (lo_bar > 0).any() or (hi_bar < 0).any():
            raise ConfigError(
                "rhc.bounds",
                f"announced needs {var}_min, {var}bar_min <= 0 <= {var}_max, {var}bar_max in every "
                "component (the constraints must contain the origin)",
            )
        own = tuple(OwnBox(lo=lo, hi=hi, deep_lo=_mul(w[s], lo_bar), deep_hi=_mul(w[s], hi_bar))
                    for s in range(public.S))
        m = np.minimum(hi, -lo)
        g_lo, g_hi = [], []
        for s in act:
            g_lo.append(_mul(1.0 - lam, np.maximum(_mul(1.0 / kabs[s], -m), own[s].deep_lo)))
            g_hi.append(_mul(1.0 - lam, np.minimum(_mul(1.0 / kabs[s], m), own[s].deep_hi)))
        for slot, s in enumerate(act):  # Lemma 2' at both ends of the population's kappa range
            for kap in (public.kappa_min[s], public.kappa_max[s]):
                b_lo, b_hi = own[s].of(kap)
                k_lo, k_hi = _interval(np.asarray(kap), g_lo[slot], g_hi[slot])
                tol = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(b_hi), b_hi, 0.0)))
                if (k_lo < b_lo - tol).any() or (k_hi > b_hi + tol).any():
                    raise ConfigError("rhc.bounds", f"announced: the global {var}-box of population "
                                                    f"{s} leaves the own box of kappa = {kap:.6g}")
        # Template rows: finite wherever some agent's own box is (kappa = +-1, w > 0: same sides).
        pat = OwnBox(lo=lo, hi=hi, deep_lo=lo_bar, deep_hi=hi_bar)
        (p_lo, p_hi), (n_lo, n_hi) = pat.of(1.0), pat.of(-1.0)
        pattern = (np.where(np.isfinite(p_lo), p_lo, n_lo), np.where(np.isfinite(p_hi), p_hi, n_hi))
        out[var] = (pattern, (np.concatenate(g_lo), np.concatenate(g_hi)), own)
    return PopulationBoxes(local_x=out["x"][0], local_u=out["u"][0], global_x=out["x"][1],
                           global_u=out["u"][1], own_x=out["x"][2], own_u=out["u"][2])


def check_announced(sc: Scenario, model: PopulationModel, boxes: PopulationBoxes) -> None:
    """Lemma 1' of docs/split.md on the team's own factors, by interval arithmetic (ConfigError).

    Every B_i lies in [lo, hi], and sum_s (1/n) sum_{N_s} alpha_i B_i lies in the deep box.
    """
    c = sc.constraints
    n = sc.n
    for var, own, lo, hi, lo_bar, hi_bar in (
        ("x", boxes.own_x, c.x_min, c.x_max, c.xbar_min, c.xbar_max),
        ("u", boxes.own_u, c.u_min, c.u_max, c.ubar_min, c.ubar_max),
    ):
        assert own is not None
        d = lo.size
        b_lo, b_hi = np.empty((n, d)), np.empty((n, d))
        for s, p in enumerate(model.pops):
            b_lo[p.members], b_hi[p.members] = own[s].of(model.kappa[p.members])
        al = model.alpha[:, None]
        a, b = _mul(al, b_lo), _mul(al, b_hi)
        deep_lo, deep_hi = np.minimum(a, b).sum(axis=0) / n, np.maximum(a, b).sum(axis=0) / n
        for found, limit, upper, key in ((b_lo, lo[None], False, f"{var}_min"),
                                         (b_hi, hi[None], True, f"{var}_max"),
                                         (deep_lo, lo_bar, False, f"{var}bar_min"),
                                         (deep_hi, hi_bar, True, f"{var}bar_max")):
            tol = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(limit), limit, 0.0)))
            with np.errstate(invalid="ignore"):
                bad = found > limit + tol if upper else found < limit - tol
            if (bad | np.isnan(found)).any():
                raise ConfigError("rhc.bounds", f"announced does not guarantee constraints.{key} "
                                                "for these sub-populations")


class _OwnSteps:
    """Agent i's announced local boxes over a horizon, B_i - kappa_i (plan of its population).

    The same arithmetic as LocalRHC.step_bounds (common/controller.py), for one population's
    block of the global plan; used alike by PopulationRHC and PopulationAgentController.
    """

    def __init__(self, boxes: PopulationBoxes, s: int, kappa: float, slot: int, d_u: int, d_x: int) -> None:
        assert boxes.own_u is not None and boxes.own_x is not None
        self.kappa, self.slot, self.d_u, self.d_x = float(kappa), slot, d_u, d_x
        self.own_u = boxes.own_u[s].of(self.kappa)
        self.own_x = boxes.own_x[s].of(self.kappa)
        self._tiles: dict[int, tuple[np.ndarray, ...]] = {}

    def bounds(self, h: int, actions: np.ndarray | None, plan: np.ndarray | None) -> StepBounds:
        """``actions`` (h, S' d_u), ``plan`` (h, S' d_x): the global plan of this step."""
        if h not in self._tiles:
            (ulo, uhi), (xlo, xhi) = self.own_u, self.own_x
            self._tiles[h] = (np.tile(ulo, h), np.tile(uhi, h), np.tile(np.maximum(xlo, -FAR), h),
                              np.tile(np.minimum(xhi, FAR), h))
        ulo_t, uhi_t, xlo_t, xhi_t = self._tiles[h]
        if self.slot < 0 or actions is None or plan is None:  # no deep state: the own box
            return StepBounds(v_lo=ulo_t, v_hi=uhi_t, y_lo=xlo_t, y_hi=xhi_t)
        j = self.slot
        kv = self.kappa * actions[:h, j * self.d_u:(j + 1) * self.d_u].reshape(-1)
        ky = self.kappa * plan[:h, j * self.d_x:(j + 1) * self.d_x].reshape(-1)
        return StepBounds(v_lo=ulo_t - kv, v_hi=uhi_t - kv, y_lo=xlo_t - ky, y_hi=xhi_t - ky)

    def project(self, u: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(u, self.own_u[0]), self.own_u[1])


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

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros(self.Bg.shape[1])
        if self.rhc is not None:
            return self.rhc.act(k, X, self.qg)
        return self.gains.theta[k] @ X + self.gains.L[k] @ self.g[k + 1]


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

    def act(self, k: int, x: np.ndarray) -> np.ndarray:
        sc, m = self.sc, self.model
        if k >= sc.T - 1:
            return np.zeros((sc.n, sc.d_u))
        X, dx = self.split(x)
        vbar = self.glob.act(k, X)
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
        self.own: list[_OwnSteps | None] = [None] * sc.n
        self.q_local = np.empty((sc.n, sc.d_x))
        slots = {int(s): j for j, s in enumerate(model.active)}
        for s, p in enumerate(model.pops):
            templates: dict[int, HorizonTemplate] = {}
            for i in p.members:
                self.local[i] = RecedingHorizon(
                    p.A, p.B, p.Q, p.R, T=sc.T, H=sc.rhc.H, v_box=bx.local_u, y_box=bx.local_x,
                    penalty=sc.rhc.penalty, settings=settings, templates=templates,
                    what=f"local RHC of agent {i} ({p.name})")
                self.q_local[i] = p.Q @ self.dr[i]
                if bx.announced:
                    self.own[i] = _OwnSteps(bx, s, float(model.kappa[i]), slots.get(s, -1),
                                            sc.d_u, sc.d_x)
        self.last_slack = 0.0

    def act(self, k: int, x: np.ndarray) -> np.ndarray:
        sc = self.sc
        if k >= sc.T - 1:
            self.last_slack = 0.0
            return np.zeros((sc.n, sc.d_u))
        X, dx = self.split(x)
        vbar = self.glob.act(k, X)
        actions, plan = self.glob.plan
        dv = np.empty((sc.n, sc.d_u))
        for i, loc in enumerate(self.local):
            q = np.broadcast_to(self.q_local[i], (sc.T, sc.d_x))
            own = self.own[i]
            if own is None:
                dv[i] = loc.act(k, dx[i], q)
            else:
                dv[i] = loc.act(k, dx[i], q, own.bounds(loc.horizon(k), actions, plan))
        self.last_slack = max([self.glob.last_slack] + [loc.last_slack for loc in self.local])
        u = self.combine(dv, vbar)
        if self.boxes.announced:
            for i, own in enumerate(self.own):
                u[i] = own.project(u[i])  # type: ignore[union-attr]
        return u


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
        self.own = (_OwnSteps(boxes, s, self.kappa, self.slot, sc.d_u, sc.d_x)
                    if boxes is not None and boxes.announced else None)
        self.last_slack = 0.0
        self.last_global = np.zeros(sc.d_u)
        self.last_vbar = np.zeros(self.active.size * sc.d_u)  # every population's global action

    def act(self, k: int, x: np.ndarray, X: np.ndarray) -> np.ndarray:
        """u_i at step k from the own state x (d_x,) and the deep states X (S, d_x)."""
        if k >= self.T - 1:
            self.last_slack = 0.0
            return np.zeros(self.d_u)
        vbar = self.glob.act(k, X[self.active].reshape(-1))
        self.last_vbar = vbar
        dx = x - self.kappa * X[self.s]
        if self.rhc is None:
            dv = (dx[None, :] @ self.theta[k].T + self.dr[None, :] @ self.M[k].T)[0]
        elif self.own is None:
            dv = self.rhc.act(k, dx, self.q_local)
            self.last_slack = max(self.glob.last_slack, self.rhc.last_slack)
        else:  # the announced split: the rest of the own box, given the global plan
            actions, plan = self.glob.plan
            dv = self.rhc.act(k, dx, self.q_local, self.own.bounds(self.rhc.horizon(k), actions, plan))
            self.last_slack = max(self.glob.last_slack, self.rhc.last_slack)
        mine = vbar.reshape(self.active.size, -1)[self.slot] if self.slot >= 0 else np.zeros(self.d_u)
        self.last_global = mine
        if self.own is not None:
            return self.own.project(dv + self.kappa * mine)
        return dv + self.kappa * mine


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

    def act(self, k: int, x: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros((self.n, self.d_u))
        return (self.gains.theta[k] @ x.reshape(-1) + self.gains.L[k] @ self.g[k + 1]).reshape(self.n, -1)


def simulate_populations(sc: Scenario, method: str = "decomposed",
                         settings: QPSettings = QPSettings()) -> Result:
    """Run a scenario with ``[[populations]]``: decomposed (LQ or RHC) or centralized (joint LQ)."""
    if method not in METHODS:
        raise ConfigError("method", f"expected {' or '.join(METHODS)} with populations, found {method!r}")
    t0 = time.perf_counter()
    model = parse_populations(sc)
    n, T = sc.n, sc.T
    if method == "centralized":
        if sc.constraints is not None:
            raise ConfigError("method", "the centralized oracle of [[populations]] is for Problem 1 only")
        ctrl: Any = JointPopulationLQ(sc, model)
    else:
        ctrl = PopulationLQ(sc, model) if sc.constraints is None else PopulationRHC(sc, model, settings)
    x = np.empty((T, n, sc.d_x))
    u = np.zeros((T, n, sc.d_u))
    w = team_noise(sc.seed, n, T, sc.d_x, sc.noise_std)
    x[0] = sc.x0
    max_slack = 0.0
    for k in range(T):
        u[k] = ctrl.act(k, x[k])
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
