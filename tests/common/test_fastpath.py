"""The exact fast path of the horizon QPs (common/control/rhc.py): when the unconstrained minimizer lies
in its boxes it is returned without piqp. Checked against piqp itself on random QPs, and the
row form (all agents at once) against the one-agent form, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from deepteams.common.control import rhc
from deepteams.common.control.qp import QPSettings
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate

_PROPERTY = settings(max_examples=200, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow])


def _model(rng: np.random.Generator, d_x: int, d_u: int):
    A = np.eye(d_x) + 0.3 * rng.standard_normal((d_x, d_x))
    B = rng.standard_normal((d_x, d_u))
    L = rng.standard_normal((d_x, d_x))
    Q = L @ L.T + 0.1 * np.eye(d_x)
    M = rng.standard_normal((d_u, d_u))
    R = M @ M.T + 0.5 * np.eye(d_u)
    return A, B, Q, R


def _boxes(rng: np.random.Generator, d: int, width: float, finite: float):
    lo = -width * rng.uniform(0.2, 1.0, d)
    hi = width * rng.uniform(0.2, 1.0, d)
    lo[rng.random(d) > finite] = -np.inf
    hi[rng.random(d) > finite] = np.inf
    return lo, hi


@given(seed=st.integers(0, 2**31 - 1), d_x=st.integers(1, 3), d_u=st.integers(1, 3),
       h=st.integers(1, 6), width=st.sampled_from([0.05, 0.5, 2.0, 20.0]),
       step_bounds=st.booleans())
@_PROPERTY
def test_fast_path_equals_piqp(seed, d_x, d_u, h, width, step_bounds) -> None:
    """Fast path taken: piqp's optimal value to 1e-9 (relative), never above it, and piqp's
    minimizer to 1e-7; piqp (default eps = 1e-10) is itself off by up to a few 1e-9 in v on
    these QPs, where the fast answer is stationary to rounding, so the test compares values and
    checks stationarity. Not taken: the very same answer as piqp's. Taken exactly when the
    unconstrained minimizer is inside every box."""
    rng = np.random.default_rng(seed)
    A, B, Q, R = _model(rng, d_x, d_u)
    v_box, y_box = _boxes(rng, d_u, width, 0.9), _boxes(rng, d_x, 4 * width, 0.6)
    tpl = rhc.HorizonTemplate.build(A, B, Q, R, h, v_box, y_box, penalty=1e4)
    y0 = rng.uniform(-1, 1, d_x) * np.minimum(1.0, 2 * width)
    q = rng.standard_normal((h, d_x))
    bounds = None
    if step_bounds:  # per-step boxes (the announced split): shifted, state sides finite
        shift_v, shift_y = 0.3 * width * rng.uniform(-1, 1, (2, h * d_u)), rng.uniform(-1, 1, h * d_x)
        bounds = rhc.StepBounds(
            v_lo=np.minimum(tpl.v_lo + shift_v[0], 0.0), v_hi=np.maximum(tpl.v_hi + shift_v[1], 0.0),
            y_lo=np.maximum(tpl.y_lo + shift_y, -rhc.FAR), y_hi=np.minimum(tpl.y_hi + shift_y, rhc.FAR))
    args = (y0, q) if bounds is None else (y0, q, bounds)
    before = rhc.STATS.fast["local"]
    v, y, slack = rhc.HorizonQP(tpl, QPSettings(), "local").solve(*args)
    fast = rhc.STATS.fast["local"] > before
    # The candidate: the unconstrained minimizer, checked exactly against the boxes.
    c = tpl.c_y0 @ y0 - tpl.GammaT @ q.reshape(-1)
    v_star = tpl.K @ c
    y_star = tpl.Phi @ y0 + tpl.Gamma @ v_star
    b = (tpl.v_lo, tpl.v_hi, tpl.y_lo, tpl.y_hi) if bounds is None else \
        (bounds.v_lo, bounds.v_hi, bounds.y_lo, bounds.y_hi)
    assert fast == bool(rhc.inside_rows(v_star[None], y_star[None], *b)[0])
    event("fast path" if fast else "piqp")
    if not fast:  # piqp, as without the fast path
        v_ref, y_ref, slack_ref = rhc.HorizonQP(tpl, QPSettings(), "local").solve(*args, try_fast=False)
        np.testing.assert_array_equal(v, v_ref)
        np.testing.assert_array_equal(y, y_ref)
        assert slack == slack_ref
        return
    v_ref, y_ref, slack_ref = rhc.HorizonQP(tpl, QPSettings(), "local").solve(*args, try_fast=False)
    assert slack == 0.0 and slack_ref <= 1e-9
    Pv = tpl.P[:tpl.v_lo.size, :tpl.v_lo.size]

    def value(v_, y_):  # the QP's objective at a point, with the least slack the point needs
        sig = np.maximum(0.0, np.maximum(y_.reshape(-1) - b[3], b[2] - y_.reshape(-1)))
        return 0.5 * v_.reshape(-1) @ Pv @ v_.reshape(-1) + c @ v_.reshape(-1) + tpl.penalty * sig.sum()

    f, f_ref = value(v, y), value(v_ref, y_ref)
    scale = 1.0 + abs(f_ref)
    assert f <= f_ref + 1e-13 * scale  # the optimum: no worse than piqp's answer
    assert f_ref - f <= 1e-9 * scale
    np.testing.assert_allclose(v, v_ref, rtol=0, atol=1e-7 * (1.0 + np.abs(v_ref).max()))
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-7 * (1.0 + np.abs(y_ref).max()))
    np.testing.assert_array_equal(v.reshape(-1), v_star)
    # Stationary: the gradient of the quadratic vanishes at the returned point.
    assert np.abs(Pv @ v.reshape(-1) + c).max() <= 1e-12 * (1 + np.abs(c).max())


def test_both_branches_are_exercised() -> None:
    """The property above sees fast and solver answers (its boxes range from tight to wide)."""
    rng = np.random.default_rng(0)
    A, B, Q, R = _model(rng, 2, 2)
    y0, q = np.array([0.5, -0.3]), np.zeros((4, 2))
    wide = rhc.HorizonTemplate.build(A, B, Q, R, 4, (np.full(2, -9.0), np.full(2, 9.0)),
                                     (np.full(2, -9.0), np.full(2, 9.0)), 1e4)
    tight = rhc.HorizonTemplate.build(A, B, Q, R, 4, (np.full(2, -1e-3), np.full(2, 1e-3)),
                                      (np.full(2, -np.inf), np.full(2, np.inf)), 1e4)
    rhc.STATS.reset()
    rhc.HorizonQP(wide, QPSettings(), "local").solve(y0, q)
    rhc.HorizonQP(tight, QPSettings(), "local").solve(y0, q)
    assert rhc.STATS.fast["local"] == 1 and rhc.STATS.solver["local"] == 1
    assert rhc.STATS.fraction("local") == 0.5


@given(seed=st.integers(0, 2**31 - 1), d_x=st.integers(1, 3), d_u=st.integers(1, 3),
       h=st.integers(1, 6), m=st.integers(1, 300))
@settings(max_examples=60, deadline=None, derandomize=True)
def test_rows_are_bit_identical_alone_or_in_a_batch(seed, d_x, d_u, h, m) -> None:
    """unconstrained_rows: row i computed among m rows equals row i computed alone, to the last
    bit, and equals the minimizer of the QP with q_tau = Q ref (to rounding)."""
    rng = np.random.default_rng(seed)
    A, B, Q, R = _model(rng, d_x, d_u)
    inf_u = (np.full(d_u, -np.inf), np.full(d_u, np.inf))
    inf_x = (np.full(d_x, -np.inf), np.full(d_x, np.inf))
    rh = rhc.RecedingHorizon(A, B, Q, R, T=h + 1, H=h, v_box=inf_u, y_box=inf_x, penalty=1e3)
    tpl = rh.template(h)
    y0, ref = rng.standard_normal((m, d_x)), rng.standard_normal((m, d_x))
    lo_v = rng.uniform(-2, 0, (m, h * d_u))
    V, Y, ok = rh.unconstrained_rows(h, y0, ref, lo_v, np.inf, -np.inf, np.inf)
    for i in sorted({0, m // 2, m - 1}):
        Vi, Yi, oki = rh.unconstrained_rows(h, y0[i:i + 1], ref[i:i + 1], lo_v[i], np.inf, -np.inf, np.inf)
        np.testing.assert_array_equal(Vi[0], V[i])
        np.testing.assert_array_equal(Yi[0], Y[i])
        assert oki[0] == ok[i] == (V[i] >= lo_v[i]).all()
        c = tpl.c_y0 @ y0[i] - tpl.GammaT @ np.tile(Q @ ref[i], h)
        v_star = tpl.K @ c
        np.testing.assert_allclose(V[i], v_star, rtol=0, atol=1e-11 * (1 + np.abs(v_star).max()))
        y_star = tpl.Phi @ y0[i] + tpl.Gamma @ v_star
        np.testing.assert_allclose(Y[i], y_star, rtol=0, atol=1e-11 * (1 + np.abs(y_star).max()))


@given(seed=st.integers(0, 2**31 - 1), d_x=st.integers(1, 3), d_u=st.integers(1, 3),
       h=st.integers(1, 6), m=st.integers(1, 300), per_row=st.booleans(), offset=st.booleans())
@settings(max_examples=60, deadline=None, derandomize=True)
def test_stacked_rows_are_unconstrained_rows(seed, d_x, d_u, h, m, per_row, offset) -> None:
    """stacked_rows (the boxes stacked over [v; y], as the team and the batched groups check
    them) gives unconstrained_rows' minimizers and verdicts, bit for bit, and row i alone is
    row i of the batch (m up to 300 crosses rows_times' switch from add.accumulate to the loop)."""
    rng = np.random.default_rng(seed)
    A, B, Q, R = _model(rng, d_x, d_u)
    inf_u = (np.full(d_u, -np.inf), np.full(d_u, np.inf))
    inf_x = (np.full(d_x, -np.inf), np.full(d_x, np.inf))
    rh = rhc.RecedingHorizon(A, B, Q, R, T=h + 1, H=h, v_box=inf_u, y_box=inf_x, penalty=1e3)
    nv, ny = h * d_u, h * d_x
    y0, ref = rng.standard_normal((m, d_x)), rng.standard_normal((m, d_x))
    shape = (m,) if per_row else ()
    v_lo, v_hi = rng.uniform(-3, 0, (*shape, nv)), rng.uniform(0, 3, (*shape, nv))
    y_lo, y_hi = rng.uniform(-6, 0, (*shape, ny)), rng.uniform(0, 6, (*shape, ny))
    off = rng.standard_normal((m, nv + ny)) * 0.1 if offset else None
    V, Y, ok = rh.unconstrained_rows(h, y0, ref, v_lo, v_hi, y_lo, y_hi, offset=off)
    lo, hi = np.concatenate((v_lo, y_lo), axis=-1), np.concatenate((v_hi, y_hi), axis=-1)
    VY, ok2 = rh.stacked_rows(h, y0, ref, lo, hi, offset=None if off is None else off.copy())
    np.testing.assert_array_equal(VY[:, :nv], V)
    np.testing.assert_array_equal(VY[:, nv:], Y)
    np.testing.assert_array_equal(ok2, ok)
    event(f"some rows inside: {bool(ok.any())}, some outside: {bool((~ok).any())}")
    for i in sorted({0, m // 2, m - 1}):
        lo_i, hi_i = (lo[i:i + 1], hi[i:i + 1]) if per_row else (lo, hi)
        VYi, oki = rh.stacked_rows(h, y0[i:i + 1], ref[i:i + 1], lo_i, hi_i,
                                   offset=None if off is None else off[i:i + 1].copy())
        np.testing.assert_array_equal(VYi[0], VY[i])
        assert oki[0] == ok2[i]


def test_rows_times_one_row_equals_that_row_of_a_large_batch() -> None:
    """Small products go through add.accumulate, large ones through the column loop: a row
    computed alone (an agent) equals the same row of the team's batch (``solve``) bit for bit."""
    rng = np.random.default_rng(7)
    for p, q in ((4, 40), (20, 20), (1, 3)):
        W = rng.standard_normal((p, q)) * 10.0 ** rng.uniform(-3, 3, (p, q))
        m = rhc._ACCUMULATE_MAX // q + 50  # the batch takes the loop
        Z = rng.standard_normal((m, p)) * 10.0 ** rng.uniform(-3, 3, (m, p))
        batch = rhc.rows_times(Z, W)
        for i in (0, m // 3, m - 1):
            np.testing.assert_array_equal(rhc.rows_times(Z[i:i + 1], W)[0], batch[i])


def test_rows_times_is_the_matrix_product() -> None:
    rng = np.random.default_rng(1)
    Z, W = rng.standard_normal((7, 5)), rng.standard_normal((5, 3))
    np.testing.assert_allclose(rhc.rows_times(Z, W), Z @ W, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("name", ["example1-constrained", "example1-constrained-attacked"])
def test_most_local_qps_of_example1_constrained_take_the_fast_path(name: str) -> None:
    sc = load(name, overrides={"team.n": 30, "team.T": 40})
    rhc.STATS.reset()
    res = simulate(sc)
    assert res.max_violation == 0.0
    total = sum(rhc.STATS.fast.values()) + sum(rhc.STATS.solver.values())
    assert total == (sc.n + 1) * (sc.T - 1)  # every QP counted once
    # Early on the action boxes bind (robots far from the formation): the active-set path.
    assert rhc.STATS.fraction("local") > 0.8 and rhc.STATS.box["local"] > 0


@given(seed=st.integers(0, 2**31 - 1), d_x=st.integers(1, 3), d_u=st.integers(1, 3),
       h=st.integers(1, 6), width=st.sampled_from([0.01, 0.1, 0.5, 2.0]), m=st.integers(1, 20),
       state_box=st.booleans())
@_PROPERTY
def test_active_set_path_equals_piqp(seed, d_x, d_u, h, width, m, state_box) -> None:
    """box_rows: where it answers (ok), a KKT point whose value is piqp's (run to eps = 1e-13)
    to 1e-8 relative and never above it (with a state box and penalty 1e4 piqp stops up to
    ~1.2e-9 relative above the KKT point; at its default eps = 1e-10 ~5e-9 on unconstrained
    states), and the same bits alone as in the batch. (piqp's minimizer itself can be off:
    on seed 0, h = 1, piqp returned -0.0082876 for the interior optimum -0.0083231, a point
    where the gradient is 1.8e-5; so values are compared, and stationarity checked.)"""
    rng = np.random.default_rng(seed)
    A, B, Q, R = _model(rng, d_x, d_u)
    v_box = _boxes(rng, d_u, width, 0.9)
    y_box = _boxes(rng, d_x, 2.0, 0.7) if state_box else (np.full(d_x, -np.inf), np.full(d_x, np.inf))
    rh = rhc.RecedingHorizon(A, B, Q, R, T=h + 1, H=h, v_box=v_box, y_box=y_box, penalty=1e4)
    tpl = rh.template(h)
    y0, ref = rng.uniform(-1, 1, (m, d_x)), rng.standard_normal((m, d_x))
    sides = (tpl.v_lo, tpl.v_hi, tpl.y_lo, tpl.y_hi)
    V0, _, ok0 = rh.unconstrained_rows(h, y0, ref, *sides)
    V, Y, ok = rh.box_rows(h, y0, ref, V0, *sides)
    nv = tpl.v_lo.size
    Pv = tpl.P[:nv, :nv]
    for i in range(m):
        Vi, Yi, oki = rh.box_rows(h, y0[i:i + 1], ref[i:i + 1], V0[i:i + 1], *sides)
        assert oki[0] == ok[i]
        np.testing.assert_array_equal(Vi[0], V[i])
        if not ok[i]:
            continue
        event("active-set answer, a bound binds" if not ok0[i] else "active-set answer, none binds")
        q = np.tile(Q @ ref[i], (h, 1))
        tight = QPSettings(eps_abs=1e-13, eps_rel=1e-13, max_iter=1000)
        v_ref, _, _ = rhc.HorizonQP(tpl, tight, "local").solve(y0[i], q, try_fast=False)
        c = tpl.c_y0 @ y0[i] - tpl.GammaT @ q.reshape(-1)

        def value(v, i=i, c=c):  # the QP's objective at v, with the least slack v needs
            y = tpl.Phi @ y0[i] + tpl.Gamma @ v
            sig = np.maximum(0.0, np.maximum(y - tpl.y_hi, tpl.y_lo - y))
            return 0.5 * v @ Pv @ v + c @ v + tpl.penalty * sig.sum()

        # piqp's answer, put back in the action box (it may leave it by its tolerance): a
        # feasible point, so its value bounds the optimum from above.
        f_ref = value(np.clip(v_ref.reshape(-1), tpl.v_lo, tpl.v_hi))
        f = value(V[i])
        assert (V[i] >= tpl.v_lo).all() and (V[i] <= tpl.v_hi).all()
        assert (Y[i] >= tpl.y_lo).all() and (Y[i] <= tpl.y_hi).all()
        assert f <= f_ref + 1e-13 * (1 + abs(f_ref))  # no worse than piqp
        assert f_ref - f <= 1e-8 * (1 + abs(f_ref))
        # KKT: the gradient vanishes on the free components, has the multiplier's sign at a bound.
        g = Pv @ V[i] + c
        at_lo, at_hi = V[i] == tpl.v_lo, V[i] == tpl.v_hi
        free = ~(at_lo | at_hi)
        assert np.abs(g[free]).max(initial=0.0) <= 1e-12 * (1 + np.abs(c).max())
        assert (g[at_lo] >= 0).all() and (g[at_hi] <= 0).all()
