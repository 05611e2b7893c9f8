"""Bounds of the local and global RHC problems (Theorems 2 and 3) and their guarantee check.

The combination u_i = dv_i + kappa_i vbar (exact gauge: kappa_i = alpha_i / (gamma_i mu))
meets Problem 2's constraints whenever interval arithmetic on the two boxes says so. That is
what the proofs of Theorems 2 and 3 argue, case by case; :func:`check_guarantee` evaluates it
directly instead of the Assumptions, which are both stricter (alpha_i in (0, 1]) and sloppier
("d, dbar < 0" for "c, cbar < 0"; m_x undefined on symmetric boxes) than the proofs. Example 1's
attacked robot (alpha_i = 90 = gamma_i, alphabar = mu = 1) passes, as the paper's Figure 4 needs.

Theorem 3's m_x is taken as min(min(b, bbar), -max(a, abar)): the largest symmetric half-width
inside both boxes, which is what its two-case definition computes where it is defined.

In the exact gauge kappa_i = alpha_i / (gamma_i mu) may exceed 1 even when alpha_i <= gamma_i
(mu < 1), so the global box is divided by kappa* = max(1, max_i |kappa_i|): then
lambda + (1 - lambda) |kappa_i| / kappa* <= 1 and both proofs go through unchanged. With
kappa_i <= 1 (the paper's setting, Example 1) kappa* = 1 and the boxes are the paper's.
The paper's method uses the boxes exactly as printed.

``announced`` (docs/split.md) replaces the fixed split by one announced per step from the global
plan: each agent keeps its own box B_i = [lo, hi] n (kappa_i / g) [lobar, hibar] (g the deep
gain), the global problem may use (1 - lambda) of the largest box G_max with kappa_i G_max in
B_i for every agent, and agent i's local problem gets exactly the rest, B_i - kappa_i (plan),
at every step of its horizon. Any u_i in B_i meets Problem 2 (own box for the agent, and the
deep sum because alpha_i kappa_i >= 0 and (1/n) sum_i alpha_i kappa_i = g, whatever the signs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.control.gauge import Gauge, make_gauge, public_quantities
from deepteams.common.errors import ConfigError

__all__ = ["Boxes", "OwnBox", "ANNOUNCED", "TIGHT", "OWN_BOX_SPLITS", "make_boxes", "kappa_star",
           "check_guarantee", "combined_ranges", "deep_caps", "team_caps"]

ANNOUNCED = "announced"
TIGHT = "tight"
OWN_BOX_SPLITS = (ANNOUNCED, TIGHT)  # the constructions with own boxes and per-step local boxes


@dataclass(frozen=True)
class OwnBox:
    """One variable's own box of an agent: [lo, hi] n kappa_i [deep_lo, deep_hi] (announced).

    ``deep_lo, deep_hi`` are the deep box divided by the deep gain g. The kappa term is the
    agent's share of the deep box; it is dropped for kappa_i = 0 (such an agent does not move
    the deep state). Public: the scenario's constraints, g, and the agent's own kappa_i.
    """

    lo: np.ndarray
    hi: np.ndarray
    deep_lo: np.ndarray
    deep_hi: np.ndarray

    def of(self, kappa: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo_i, hi_i) for a scalar kappa_i -> (d,), or for kappa (n,) -> (n, d)."""
        k = np.asarray(kappa, dtype=float)[..., None]
        a, b = _scale(k, self.deep_lo), _scale(k, self.deep_hi)
        zero = k == 0
        lo = np.maximum(self.lo, np.where(zero, -np.inf, np.minimum(a, b)))
        hi = np.minimum(self.hi, np.where(zero, np.inf, np.maximum(a, b)))
        return lo, hi


@dataclass(frozen=True)
class Boxes:
    """Local box (same for every agent) and global box; each side shape (d_x,) or (d_u,).

    With the announced split, ``own_x``/``own_u`` give every agent's own box and the local
    boxes are per step, B_i - kappa_i (global plan); ``local_x``/``local_u`` are then the own
    boxes of an agent with kappa_i = kappa_max, kept for the template's row pattern.
    """

    local_x: tuple[np.ndarray, np.ndarray]
    local_u: tuple[np.ndarray, np.ndarray]
    global_x: tuple[np.ndarray, np.ndarray]
    global_u: tuple[np.ndarray, np.ndarray]
    own_x: OwnBox | None = None
    own_u: OwnBox | None = None
    priced: bool = False  # the tight split in the exact gauge: the local problems get the price

    @property
    def announced(self) -> bool:
        return self.own_u is not None


def _scale(k: float | np.ndarray, v: np.ndarray) -> np.ndarray:
    """k * v with 0 * inf = 0 (interval arithmetic)."""
    with np.errstate(invalid="ignore"):
        out = np.multiply(k, v)
    return np.where(np.asarray(k) == 0, 0.0, out)


def _theorem2(lo: np.ndarray, hi: np.ndarray, lo_bar: np.ndarray, hi_bar: np.ndarray,
              alpha_bar: float, lam: float):
    base_lo = np.maximum(_scale(alpha_bar, lo), lo_bar)
    base_hi = np.minimum(_scale(alpha_bar, hi), hi_bar)
    return (lam * base_lo, lam * base_hi), ((1 - lam) * base_lo, (1 - lam) * base_hi)


def _theorem3(lo: np.ndarray, hi: np.ndarray, lo_bar: np.ndarray, hi_bar: np.ndarray,
              lam: float, what: str):
    m = np.minimum(np.minimum(hi, hi_bar), -np.maximum(lo, lo_bar))
    if (m <= 0).any():
        raise ConfigError(
            "rhc.bounds",
            f"theorem3 needs {what}_min, {what}bar_min < 0 < {what}_max, {what}bar_max in every "
            f"component (the symmetric half-width m is {m.tolist()}); use theorem2",
        )
    return (-lam * m, lam * m), (-(1 - lam) * m, (1 - lam) * m)


def kappa_star(gauge: Gauge, kappa_max: float) -> float:
    """Divisor of the global box: max(1, max_i |kappa_i|) in the exact gauge, 1 in the paper's."""
    return max(1.0, kappa_max) if gauge.method == "decomposed" else 1.0


def _contains_origin(lo, hi, lo_bar, hi_bar, what: str, name: str = ANNOUNCED) -> None:
    if (lo > 0).any() or (hi < 0).any() or (lo_bar > 0).any() or (hi_bar < 0).any():
        raise ConfigError(
            "rhc.bounds",
            f"{name} needs {what}_min, {what}bar_min <= 0 <= {what}_max, {what}bar_max in every "
            "component (the constraints must contain the origin)",
        )


def _fill(U: np.ndarray, w: np.ndarray, budget: float) -> float:
    """The largest t >= 0 with (1/n) sum_i min(U_i, w_i t) <= budget (U_i >= 0, w_i >= 0).

    Piecewise linear and nondecreasing in t: the breakpoints b_i = U_i / w_i sorted, the
    segment where the sum crosses n budget solved exactly. inf when budget is infinite; the
    last breakpoint when every agent's whole side fits (then min(U_i, w_i t) = U_i for all).
    """
    n = U.size
    if not np.isfinite(budget):
        return float("inf")
    on = w > 0
    U, w = U[on], w[on]
    if U.size == 0:
        return float("inf")
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(np.isfinite(U), U / w, np.inf)
    order = np.argsort(b, kind="stable")
    b, U, w = b[order], U[order], w[order]
    # At t = b_k: sum_{j<k} U_j + t sum_{j>=k} w_j (agents j < k are at their side).
    U_before = np.concatenate([[0.0], np.cumsum(np.where(np.isfinite(U), U, 0.0))[:-1]])
    w_after = np.cumsum(w[::-1])[::-1]
    with np.errstate(invalid="ignore"):
        at = U_before + np.where(np.isfinite(b), b * w_after, np.inf)
    over = np.flatnonzero(at > n * budget)
    if over.size == 0:
        return float(b[-1])  # every side fits: t = the last breakpoint (finite)
    k = int(over[0])
    return float((n * budget - U_before[k]) / w_after[k])


def deep_caps(alpha: np.ndarray, kappa: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              lo_bar: np.ndarray, hi_bar: np.ndarray, deep_gain: float = 1.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """(t_lo, t_hi) per component: the tight split's deep share, docs/split.md ("Tight boxes").

    Agent i's own box is [lo, hi] n kappa_i [t_lo, t_hi]. t_hi is the largest t with
    (1/n) sum_i min(U_i, alpha_i kappa_i t) <= hibar, U_i = max(alpha_i lo, alpha_i hi): the
    most the deep sum of the own boxes can reach (Lemma T); likewise t_lo. Never less than the
    announced share hibar / g (resp. lobar / g), so the own boxes contain the announced ones.
    """
    w = alpha * kappa  # >= 0 for every agent
    n = alpha.size
    t_lo, t_hi = np.empty(lo.size), np.empty(lo.size)
    for j in range(lo.size):
        a, b = _scale(alpha, np.full(n, lo[j])), _scale(alpha, np.full(n, hi[j]))
        up = _fill(np.maximum(a, b), w, float(hi_bar[j]))
        down = _fill(-np.minimum(a, b), w, float(-lo_bar[j]))
        # 1e-12 below the exact value (rounding of the sum), never below the announced share.
        t_hi[j] = max(up * (1.0 - 1e-12), hi_bar[j] / deep_gain)
        t_lo[j] = min(-down * (1.0 - 1e-12), lo_bar[j] / deep_gain)
    return t_lo, t_hi


def team_caps(scenario, alpha: np.ndarray, gamma: np.ndarray) -> np.ndarray | None:
    """The tight split's caps of a team in the exact gauge as one vector
    [x t_lo, x t_hi, u t_lo, u t_hi] (2 (d_x + d_u),), finite (0 where a deep side is
    infinite: no cap is needed there); None unless ``rhc.bounds = "tight"``. What the cloud
    server computes from the registrations, as kappa_max (public, common/structures/base.py)."""
    c = scenario.constraints
    if c is None or scenario.rhc.bounds != TIGHT:
        return None
    mu = float(np.sum(alpha * alpha / gamma) / alpha.size)
    kappa = alpha / (gamma * mu)
    parts = []
    for lo, hi, lo_bar, hi_bar in ((c.x_min, c.x_max, c.xbar_min, c.xbar_max),
                                   (c.u_min, c.u_max, c.ubar_min, c.ubar_max)):
        t_lo, t_hi = deep_caps(alpha, kappa, lo, hi, lo_bar, hi_bar)
        parts += [np.where(np.isfinite(lo_bar), t_lo, 0.0), np.where(np.isfinite(hi_bar), t_hi, 0.0)]
    return np.concatenate(parts)


def _unpack_caps(caps: np.ndarray, scenario, deep_gain_scale: float):
    """[x t_lo, x t_hi, u t_lo, u t_hi] -> ((t_lo, t_hi) of x, of u), inf where the deep side is."""
    c = scenario.constraints
    d_x, d_u = c.x_min.size, c.u_min.size
    cuts = np.cumsum([d_x, d_x, d_u])
    xl, xh, ul, uh = np.split(np.asarray(caps, dtype=float), cuts)
    out = []
    for t_lo, t_hi, lo_bar, hi_bar in ((xl, xh, c.xbar_min, c.xbar_max), (ul, uh, c.ubar_min, c.ubar_max)):
        out.append((np.where(np.isfinite(lo_bar), t_lo * deep_gain_scale, -np.inf),
                    np.where(np.isfinite(hi_bar), t_hi * deep_gain_scale, np.inf)))
    return out


def _announced(lo: np.ndarray, hi: np.ndarray, lo_bar: np.ndarray, hi_bar: np.ndarray,
               deep_gain: float, kappa_max: float, lam: float, what: str,
               caps: tuple[np.ndarray, np.ndarray] | None = None):
    """(own box, global box, pattern box) of one variable for the announced split; with
    ``caps`` (t_lo, t_hi) the tight split's own boxes [lo, hi] n kappa_i [t_lo, t_hi] and its
    global box, sized for kappa = g (the alpha-weighted mean of the kappa_i) instead of
    kappa_max (docs/split.md, "The tight split")."""
    _contains_origin(lo, hi, lo_bar, hi_bar, what, ANNOUNCED if caps is None else TIGHT)
    share_lo, share_hi = lo_bar / deep_gain, hi_bar / deep_gain
    if caps is None:
        own = OwnBox(lo=lo, hi=hi, deep_lo=share_lo, deep_hi=share_hi)
    else:
        own = OwnBox(lo=lo, hi=hi, deep_lo=np.minimum(caps[0], share_lo),
                     deep_hi=np.maximum(caps[1], share_hi))
    # Largest G with kappa G inside [lo, hi] for every |kappa| <= kappa_max, whatever its sign,
    # and g G inside the deep box: then every agent's own box contains kappa_i G.
    m = np.minimum(hi, -lo)
    carry = kappa_max if caps is None else deep_gain
    g_lo = np.maximum(_scale(1.0 / carry, -m), share_lo)
    g_hi = np.minimum(_scale(1.0 / carry, m), share_hi)
    glob = (_scale(1.0 - lam, g_lo), _scale(1.0 - lam, g_hi))
    # Template rows: a side is bounded for some agent if it is for kappa = +-kappa_max.
    (p_lo, p_hi), (n_lo, n_hi) = own.of(kappa_max), own.of(-kappa_max)
    pattern = (np.where(np.isfinite(p_lo), p_lo, n_lo), np.where(np.isfinite(p_hi), p_hi, n_hi))
    return own, glob, pattern


def make_boxes(scenario, gauge: Gauge, kappa_max: float, caps: np.ndarray | None = None) -> Boxes:
    """The boxes of Problems 3 and 4 for the scenario's bound construction.

    ``kappa_max`` = max_i |kappa_i| over the team (a public quantity of the run); ``caps``: the
    tight split's public caps (:func:`team_caps`, exact gauge), needed when bounds = "tight".
    """
    c = scenario.constraints
    lam = scenario.rhc.lam
    if scenario.rhc.bounds in OWN_BOX_SPLITS:
        cx = cu = None
        if scenario.rhc.bounds == TIGHT:
            if caps is None:
                raise ConfigError("rhc.bounds", "tight needs the team's caps (public parameters)")
            # kappa_i t is gauge-free: the paper's kappa_i is mu times the exact one.
            scale = 1.0 if gauge.method == "decomposed" else 1.0 / gauge.mu
            cx, cu = _unpack_caps(caps, scenario, scale)
        ox, gx, lx = _announced(c.x_min, c.x_max, c.xbar_min, c.xbar_max, gauge.deep_gain,
                                kappa_max, lam, "x", cx)
        ou, gu, lu = _announced(c.u_min, c.u_max, c.ubar_min, c.ubar_max, gauge.deep_gain,
                                kappa_max, lam, "u", cu)
        return Boxes(local_x=lx, local_u=lu, global_x=gx, global_u=gu, own_x=ox, own_u=ou,
                     priced=scenario.rhc.bounds == TIGHT and gauge.method == "decomposed")
    if scenario.rhc.bounds == "theorem2":
        lx, gx = _theorem2(c.x_min, c.x_max, c.xbar_min, c.xbar_max, gauge.alpha_bar, lam)
        lu, gu = _theorem2(c.u_min, c.u_max, c.ubar_min, c.ubar_max, gauge.alpha_bar, lam)
    else:
        lx, gx = _theorem3(c.x_min, c.x_max, c.xbar_min, c.xbar_max, lam, "x")
        lu, gu = _theorem3(c.u_min, c.u_max, c.ubar_min, c.ubar_max, lam, "u")
    ks = kappa_star(gauge, kappa_max)
    gx = (gx[0] / ks, gx[1] / ks)
    gu = (gu[0] / ks, gu[1] / ks)
    return Boxes(local_x=lx, local_u=lu, global_x=gx, global_u=gu)


def combined_ranges(local: tuple[np.ndarray, np.ndarray], glob: tuple[np.ndarray, np.ndarray],
                    alpha: np.ndarray, kappa: np.ndarray, deep_gain: float):
    """Ranges of y_i = dy_i + kappa_i ybar (n, d) and of (1/n) sum alpha_i y_i (d,)."""
    llo, lhi = local
    glo, ghi = glob
    k = kappa[:, None]
    a, b = _scale(k, glo[None, :]), _scale(k, ghi[None, :])
    ind_lo = llo[None, :] + np.minimum(a, b)
    ind_hi = lhi[None, :] + np.maximum(a, b)
    al = alpha[:, None]
    a, b = _scale(al, llo[None, :]), _scale(al, lhi[None, :])
    n = alpha.size
    ga, gb = _scale(deep_gain, glo), _scale(deep_gain, ghi)
    deep_lo = np.minimum(a, b).sum(axis=0) / n + np.minimum(ga, gb)
    deep_hi = np.maximum(a, b).sum(axis=0) / n + np.maximum(ga, gb)
    return (ind_lo, ind_hi), (deep_lo, deep_hi)


def _exceeds(found: np.ndarray, limit: np.ndarray, upper: bool) -> np.ndarray:
    tol = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(limit), limit, 0.0)))
    with np.errstate(invalid="ignore"):
        bad = found > limit + tol if upper else found < limit - tol
    return bad | np.isnan(found)


def _check_announced(scenario, boxes: Boxes, kappa: np.ndarray, deep_gain: float) -> None:
    """The interval argument of docs/split.md on the team's own factors (raises ConfigError).

    (i) every agent's own box contains kappa_i G (its local problem may always answer 0; with
    the tight split only the agents with |kappa_i| <= g are promised that); (ii) the own boxes
    lie in [lo, hi]; (iii) (1/n) sum_i alpha_i B_i, in interval arithmetic, lies in the deep box.
    """
    carries = np.abs(kappa) <= (deep_gain if scenario.rhc.bounds == TIGHT else np.inf)
    c = scenario.constraints
    alpha = scenario.alpha
    n = alpha.size
    for var, own, glob, lo_bar, hi_bar in (
        ("x", boxes.own_x, boxes.global_x, c.xbar_min, c.xbar_max),
        ("u", boxes.own_u, boxes.global_u, c.ubar_min, c.ubar_max),
    ):
        assert own is not None
        b_lo, b_hi = own.of(kappa)  # (n, d)
        k = kappa[:, None]
        a, b = _scale(k, glob[0][None, :]), _scale(k, glob[1][None, :])
        for found, limit, upper in ((np.minimum(a, b), b_lo, False), (np.maximum(a, b), b_hi, True)):
            bad = _exceeds(found, limit, upper) & carries[:, None]
            if bad.any():
                i, j = map(int, np.argwhere(bad)[0])
                raise ConfigError(
                    "rhc.bounds",
                    f"{scenario.rhc.bounds}: the global {var}-box reaches {found[i, j]:.6g} for agent {i} "
                    f"(kappa = {kappa[i]:.6g}) beyond its own box {limit[i, j]:.6g} in {var}[{j}]",
                )
        for found, limit, upper, key in ((b_lo, own.lo, False, f"{var}_min"),
                                         (b_hi, own.hi, True, f"{var}_max")):
            if _exceeds(found, limit[None, :], upper).any():
                raise ConfigError("rhc.bounds", f"{scenario.rhc.bounds} does not guarantee "
                                                f"constraints.{key}")
        al = alpha[:, None]
        a, b = _scale(al, b_lo), _scale(al, b_hi)
        deep_lo, deep_hi = np.minimum(a, b).sum(axis=0) / n, np.maximum(a, b).sum(axis=0) / n
        for found, limit, upper, key in ((deep_lo, lo_bar, False, f"{var}bar_min"),
                                         (deep_hi, hi_bar, True, f"{var}bar_max")):
            bad = _exceeds(found, limit, upper)
            if bad.any():
                j = int(np.argmax(bad))
                raise ConfigError(
                    "rhc.bounds",
                    f"{scenario.rhc.bounds} does not guarantee constraints.{key}: the deep {var}[{j}] can "
                    f"reach {found[j]:.6g} beyond {limit[j]:.6g} (deep gain {deep_gain:.6g})",
                )


def check_guarantee(scenario, method: str = "decomposed") -> Boxes:
    """Raise ConfigError unless the chosen construction provably keeps Problem 2's constraints."""
    mu, alpha_bar, r_bar, _ = public_quantities(scenario.alpha, scenario.gamma, scenario.r)
    gauge = make_gauge(method, mu, alpha_bar, r_bar)
    if scenario.rhc.bounds in OWN_BOX_SPLITS:
        kappa = gauge.kappa(scenario.alpha, scenario.gamma)
        boxes = make_boxes(scenario, gauge, float(np.max(np.abs(kappa))),
                           team_caps(scenario, scenario.alpha, scenario.gamma))
        _check_announced(scenario, boxes, kappa, gauge.deep_gain)
        return boxes
    if scenario.rhc.bounds == "theorem2" and alpha_bar <= 0:
        raise ConfigError(
            "rhc.bounds", f"theorem2 needs alphabar > 0 (found {alpha_bar:.6g}); use theorem3"
        )
    kappa = gauge.kappa(scenario.alpha, scenario.gamma)
    boxes = make_boxes(scenario, gauge, float(np.max(np.abs(kappa))))
    c = scenario.constraints
    for var, local, glob, lo, hi, lo_bar, hi_bar in (
        ("x", boxes.local_x, boxes.global_x, c.x_min, c.x_max, c.xbar_min, c.xbar_max),
        ("u", boxes.local_u, boxes.global_u, c.u_min, c.u_max, c.ubar_min, c.ubar_max),
    ):
        for box, name in ((local, "local"), (glob, "global")):
            if (box[0] > box[1]).any():
                raise ConfigError(
                    "rhc.bounds",
                    f"{scenario.rhc.bounds} gives an empty {name} {var}-box {box[0].tolist()} .. "
                    f"{box[1].tolist()}; the constraints must contain the origin",
                )
        (ilo, ihi), (dlo, dhi) = combined_ranges(local, glob, scenario.alpha, kappa, gauge.deep_gain)
        checks = (
            (ilo, lo, False, f"{var}_min"), (ihi, hi, True, f"{var}_max"),
        )
        for found, limit, upper, key in checks:
            bad = _exceeds(found, limit[None, :], upper)
            if bad.any():
                i, j = map(int, np.argwhere(bad)[0])
                raise ConfigError(
                    "rhc.bounds",
                    f"{scenario.rhc.bounds} does not guarantee constraints.{key}: agent {i} "
                    f"(alpha/(gamma mu) = {kappa[i]:.6g}) can reach {var}[{j}] = "
                    f"{found[i, j]:.6g} beyond {limit[j]:.6g}; lower the factors, change lambda "
                    "or use the other construction",
                )
        for found, limit, upper, key in (
            (dlo, lo_bar, False, f"{var}bar_min"), (dhi, hi_bar, True, f"{var}bar_max"),
        ):
            bad = _exceeds(found, limit, upper)
            if bad.any():
                j = int(np.argmax(bad))
                raise ConfigError(
                    "rhc.bounds",
                    f"{scenario.rhc.bounds} does not guarantee constraints.{key}: the deep "
                    f"{var}[{j}] can reach {found[j]:.6g} beyond {limit[j]:.6g} "
                    f"(alphabar = {alpha_bar:.6g}, mu = {mu:.6g})",
                )
    return boxes
