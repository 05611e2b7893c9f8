"""The boxes of the sub-populations' receding horizon (Section 4A): the paper's split per population
(Theorems 2/3) and the announced split (docs/split.md, "Sub-populations"): each agent's own box,
its population's share of the deep box, the global boxes, and an agent's local boxes per step.

From the public parameters only (PopulationPublic), so the in-process controllers and every
agent process build the same boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.control.bounds import ANNOUNCED, TIGHT, OwnBox
from deepteams.common.control.rhc import FAR, StepBounds
from deepteams.common.errors import ConfigError
from deepteams.common.model.populations import PopulationModel, PopulationPublic, population_public
from deepteams.common.model.scenario import Scenario

__all__ = ["PopulationBoxes", "population_boxes", "public_boxes", "deep_shares", "check_announced",
           "OwnSteps"]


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
    priced: bool = False  # the tight split: the local problems get the global plan's price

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
    if sc.rhc.bounds in (ANNOUNCED, TIGHT):
        return _announced_boxes(sc, public, tight=sc.rhc.bounds == TIGHT)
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


def _announced_boxes(sc: Scenario, public: PopulationPublic, tight: bool = False) -> PopulationBoxes:
    """The announced split for sub-populations (docs/split.md, "Sub-populations"), public data only.

    ``tight``: the global box of xbar_s sized for kappa = 1 (the alpha-weighted mean of the
    kappa_i of N_s) instead of kappa_abs_s, and the price (docs/split.md, "Tight boxes for
    sub-populations"); the own boxes are the announced ones. Lemma 2' then holds for the agents
    with |kappa_i| <= 1 only, and is checked for them.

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
        carry = np.ones(public.S) if tight else kabs
        for s in act:
            g_lo.append(_mul(1.0 - lam, np.maximum(_mul(1.0 / carry[s], -m), own[s].deep_lo)))
            g_hi.append(_mul(1.0 - lam, np.minimum(_mul(1.0 / carry[s], m), own[s].deep_hi)))
        for slot, s in enumerate(act):  # Lemma 2' at both ends of the population's kappa range
            ends = (public.kappa_min[s], public.kappa_max[s])
            for kap in (np.clip(ends, -1.0, 1.0) if tight else ends):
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
                           global_u=out["u"][1], own_x=out["x"][2], own_u=out["u"][2], priced=tight)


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


class OwnSteps:
    """Agent i's announced local boxes over a horizon, B_i - kappa_i (plan of its population).

    The same arithmetic as LocalRHC.step_bounds (common/control/controller.py), for one population's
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
