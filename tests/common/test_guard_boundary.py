"""The feasibility guard (``check_guarantee``, run at load) at its boundary, and against a worst
case computed here without it.

Boundary: with homogeneous factors alpha_i = gamma_i = a, Theorem 2's combination
u_i = dv_i + kappa_i vbar reaches lambda a d + (1 - lambda) d at most (d = u_max), so a = 1 is
exactly at the bound (accepted) and a = 1 + 1e-9 is beyond it (refused); Theorem 3 with
ubar_max = u_max reaches a lambda m + (1 - lambda) m in the deep action, the same boundary.

Property: for random factors, boxes and lambda, the boxes of Problems 3 and 4 are written here
from the paper's Theorems 2 and 3 (with the exact gauge's kappa_i = alpha_i / (gamma_i mu) and
the global box divided by kappa* = max(1, max_i |kappa_i|), as common/control/bounds.py documents), and
the worst case of every agent's action and state and of the deep ones is found by enumerating
the vertices of the boxes. The guard must accept exactly the scenarios whose worst case is inside
Problem 2's constraints (up to rounding).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepteams.common.control.bounds import make_boxes
from deepteams.common.control.gauge import make_gauge, public_quantities
from deepteams.common.errors import ConfigError
from deepteams.common.model.scenario import load_text


def _text(alpha, gamma, lam: float, bounds: str, box: dict[str, list[float]]) -> str:
    n = len(alpha)
    lines = "\n".join(f"{k} = {v}" for k, v in box.items())
    return f"""
name = "guard"
seed = 0
[team]
n = {n}
T = 4
[dynamics]
A = [[1.0, 0.0], [0.0, 1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
[cost]
Q = [[1.0, 0.0], [0.0, 1.0]]
R = [[1.0, 0.0], [0.0, 1.0]]
Qbar = [[1.0, 0.0], [0.0, 1.0]]
s = [1.0, 1.0]
[agents]
alpha = {list(map(float, alpha))}
gamma = {list(map(float, gamma))}
x0 = {[[0.0, 0.0]] * n}
[constraints]
{lines}
[rhc]
H = 3
lambda = {lam!r}
bounds = "{bounds}"
"""


# Action boxes only: the state boxes have the same structure and would cross at the same a.
BOX = {"u_min": [-0.2, -0.2], "u_max": [0.2, 0.2], "ubar_min": [-1.0, -1.0], "ubar_max": [1.0, 1.0]}


def _accepted(text: str) -> bool:
    return _loaded(text) is not None


def _loaded(text: str):
    """The scenario, or None when the guard refuses it."""
    try:
        return load_text(text)
    except ConfigError as exc:
        assert exc.field == "rhc.bounds" and "does not guarantee" in str(exc), str(exc)
        return None


@pytest.mark.parametrize("lam", [0.1, 0.5, 0.9])
def test_theorem2_accepts_the_bound_and_refuses_just_beyond_it(lam: float) -> None:
    for a, ok in ((1.0, True), (1.0 - 1e-9, True), (1.0 + 1e-9, False), (1.0 + 1e-6, False)):
        text = _text([a] * 4, [a] * 4, lam, "theorem2", BOX)
        assert _accepted(text) == ok, (a, lam)
    with pytest.raises(ConfigError, match=r"constraints\.u_m(in|ax)"):
        load_text(_text([1.0 + 1e-9] * 4, [1.0 + 1e-9] * 4, lam, "theorem2", BOX))


@pytest.mark.parametrize("lam", [0.1, 0.5, 0.9])
def test_theorem3_accepts_the_deep_bound_and_refuses_just_beyond_it(lam: float) -> None:
    box = dict(BOX, ubar_min=[-0.2, -0.2], ubar_max=[0.2, 0.2])
    for a, ok in ((1.0, True), (1.0 + 1e-9, False), (1.0 + 1e-6, False)):
        assert _accepted(_text([a] * 4, [a] * 4, lam, "theorem3", box)) == ok, (a, lam)
    with pytest.raises(ConfigError, match=r"constraints\.ubar_m(in|ax)"):
        load_text(_text([1.0 + 1e-9] * 4, [1.0 + 1e-9] * 4, lam, "theorem3", box))


# --- the worst case, without the guard ------------------------------------------------------

def _paper_boxes(alpha, gamma, lam, bounds, lo, hi, lo_bar, hi_bar):
    """((local lo, hi), (global lo, hi)) of one variable, from Theorem 2 / 3 and kappa*."""
    mu = np.mean(alpha**2 / gamma)
    kstar = max(1.0, float(np.max(np.abs(alpha / (gamma * mu)))))
    if bounds == "theorem2":
        abar = np.mean(alpha)
        b_lo, b_hi = np.maximum(abar * lo, lo_bar), np.minimum(abar * hi, hi_bar)
    else:
        m = np.minimum(np.minimum(hi, hi_bar), -np.maximum(lo, lo_bar))
        b_lo, b_hi = -m, m
    return (lam * b_lo, lam * b_hi), ((1 - lam) * b_lo / kstar, (1 - lam) * b_hi / kstar)


def _worst_inside(alpha, gamma, lam, bounds, lo, hi, lo_bar, hi_bar, slack: float) -> bool:
    """Every vertex of the boxes gives y_i = dy_i + kappa_i ybar in [lo, hi] for every agent and
    (1/n) sum alpha_i y_i in [lo_bar, hi_bar], each within ``slack`` (relative to the side)."""
    n = alpha.size
    mu = np.mean(alpha**2 / gamma)
    kappa = alpha / (gamma * mu)
    (llo, lhi), (glo, ghi) = _paper_boxes(alpha, gamma, lam, bounds, lo, hi, lo_bar, hi_bar)

    def inside(v: float, a: float, b: float) -> bool:
        return a - slack * max(1.0, abs(a)) <= v <= b + slack * max(1.0, abs(b))

    for j in range(lo.size):
        for g in (glo[j], ghi[j]):
            for i in range(n):
                for d in (llo[j], lhi[j]):
                    if not inside(d + kappa[i] * g, lo[j], hi[j]):
                        return False
            for ds in itertools.product((llo[j], lhi[j]), repeat=n):
                deep = sum(alpha[i] * (ds[i] + kappa[i] * g) for i in range(n)) / n
                if not inside(deep, lo_bar[j], hi_bar[j]):
                    return False
    return True


def _side(draw, lo: float, hi: float) -> float:
    return draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))


@st.composite
def cases(draw):
    n = 3
    bounds = draw(st.sampled_from(["theorem2", "theorem3"]))
    if draw(st.booleans()):  # near the homogeneous boundary a = 1
        a = draw(st.floats(0.8, 1.2))
        alpha = np.full(n, a)
        gamma = alpha.copy()
    else:
        alpha = np.array([draw(st.floats(0.3, 1.6)) for _ in range(n)])
        gamma = alpha.copy() if draw(st.booleans()) else np.array(
            [draw(st.floats(0.3, 1.6)) for _ in range(n)])
    lam = draw(st.floats(0.05, 0.95))
    box = {}
    for var, scale in (("x", 5.0), ("u", 0.2)):
        hi, lo = _side(draw, 0.1, 1.0) * scale, -_side(draw, 0.1, 1.0) * scale
        box[f"{var}_min"], box[f"{var}_max"] = [lo, lo], [hi, hi]
        hi_bar, lo_bar = _side(draw, 0.1, 2.0) * scale, -_side(draw, 0.1, 2.0) * scale
        box[f"{var}bar_min"], box[f"{var}bar_max"] = [lo_bar, lo_bar], [hi_bar, hi_bar]
    return alpha, gamma, lam, bounds, box


@given(case=cases())
@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
def test_the_guard_accepts_exactly_the_scenarios_whose_worst_case_is_inside(case) -> None:
    alpha, gamma, lam, bounds, box = case
    sc = _loaded(_text(alpha, gamma, lam, bounds, box))
    accepted = sc is not None
    b = {k: np.array(v) for k, v in box.items()}
    args = (alpha, gamma, lam, bounds)
    xs = (b["x_min"], b["x_max"], b["xbar_min"], b["xbar_max"])
    us = (b["u_min"], b["u_max"], b["ubar_min"], b["ubar_max"])
    if accepted:  # the boxes the controllers get are the ones checked here
        mu, alpha_bar, r_bar, kappa_max = public_quantities(sc.alpha, sc.gamma, sc.r)
        boxes = make_boxes(sc, make_gauge("decomposed", mu, alpha_bar, r_bar), kappa_max)
        for (loc, glob), sides in (((boxes.local_x, boxes.global_x), xs),
                                   ((boxes.local_u, boxes.global_u), us)):
            want_loc, want_glob = _paper_boxes(*args, *sides)
            np.testing.assert_allclose(np.array(loc), np.array(want_loc), rtol=1e-12, atol=0)
            np.testing.assert_allclose(np.array(glob), np.array(want_glob), rtol=1e-12, atol=0)
    if accepted:  # sound: nothing the guard lets through can leave Problem 2's constraints
        assert _worst_inside(*args, *xs, slack=1e-9) and _worst_inside(*args, *us, slack=1e-9)
    else:  # and not needlessly strict: what it refuses does leave them
        assert not (_worst_inside(*args, *xs, slack=-1e-9) and _worst_inside(*args, *us, slack=-1e-9))
