"""The tight split (rhc.bounds = "tight", docs/split.md) and the default construction: water-filled
own boxes, a global box sized for the mean kappa, coordination rounds; the same guarantee as the
announced split, checked here without the code's own interval arithmetic."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepteams.common.control.bounds import check_guarantee, deep_caps, team_caps
from deepteams.common.control.rounds import next_boxes
from deepteams.common.model.generate import random_tables
from deepteams.common.model.scenario import from_dict, load
from deepteams.common.simulate import public_of, simulate
from deepteams.common.structures import structure_of

_MANY = settings(max_examples=150, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])


def _tables(theorem: str, seed: int, n: int = 6, deep_box: tuple[float, float] | None = None,
            qbar: float | None = None, **rhc: Any) -> dict[str, Any]:
    """A recursively feasible random scenario without rhc.bounds (the default), optionally with
    deep boxes of ``deep_box`` times the agent boxes (state, action) and Qbar = qbar I."""
    t = random_tables(np.random.default_rng(seed), n=n, T=10, H=4, constrained=theorem,
                      recursively_feasible=True)
    if deep_box is not None:
        c = t["constraints"]
        for var, f in (("x", deep_box[0]), ("u", deep_box[1])):
            c[f"{var}bar_min"] = [f * v for v in c[f"{var}_min"]]
            c[f"{var}bar_max"] = [f * v for v in c[f"{var}_max"]]
    if qbar is not None:
        t["cost"]["Qbar"] = (qbar * np.eye(len(t["cost"]["Q"]))).tolist()
    t["rhc"] = {"H": 4, **rhc}
    return t


# ----------------------------------------------------------------------------- the default


def test_no_bounds_line_gets_the_tight_split_and_lambda_0_3() -> None:
    sc = from_dict(_tables("theorem2", 1))
    assert (sc.rhc.bounds, sc.rhc.bounds_chosen, sc.rhc.lam) == ("tight", True, 0.3)
    sc = from_dict(_tables("theorem3", 1, **{"lambda": 0.3}))
    assert (sc.rhc.bounds, sc.rhc.lam) == ("tight", 0.3)  # an explicit lambda is kept


@pytest.mark.parametrize("bounds", ["theorem2", "theorem3", "announced", "tight"])
def test_an_explicit_bounds_value_is_kept(bounds: str) -> None:
    sc = from_dict(_tables("theorem3" if bounds == "theorem3" else "theorem2", 2, bounds=bounds))
    assert (sc.rhc.bounds, sc.rhc.bounds_chosen, sc.rhc.lam) == (bounds, False, 0.5)


def test_sub_populations_default_to_their_tight_split() -> None:
    sc = load("leader-follower-constrained", overrides={"team.n": 5})
    assert sc.rhc.bounds == "announced"  # as the file says
    from deepteams.common.model.scenario import load_text

    text = load("leader-follower-constrained").source.replace('bounds = "announced"\n', "")
    sc = load_text(text, overrides={"team.n": 5})
    assert (sc.rhc.bounds, sc.rhc.bounds_chosen) == ("tight", True)


# ----------------------------------------------------------------------------- the caps


@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 7))
@settings(max_examples=200, deadline=None, derandomize=True)
def test_the_caps_are_the_largest_share_the_deep_box_allows(seed: int, n: int) -> None:
    """t_hi against a bisection written here: the deep sum of the own boxes' upper ends stays in
    the deep box at t_hi and leaves it just above (unless every agent's whole side fits)."""
    rng = np.random.default_rng(seed)
    alpha = rng.uniform(-1, 1, n)
    gamma = np.abs(alpha) + rng.uniform(0.05, 1.0, n)
    kappa = alpha / (gamma * np.mean(alpha**2 / gamma))
    lo, hi = -rng.uniform(0.1, 2, 1), rng.uniform(0.1, 2, 1)
    lo_bar, hi_bar = -rng.uniform(0.0, 2, 1), rng.uniform(0.0, 2, 1)
    t_lo, t_hi = deep_caps(alpha, kappa, lo, hi, lo_bar, hi_bar)

    def upper(t: float) -> float:  # the most (1/n) sum alpha_i z_i reaches, z_i in B_i(t)
        z = [max(alpha[i] * hi[0], alpha[i] * lo[0]) if kappa[i] == 0 else
             max(alpha[i] * max(lo[0], min(kappa[i] * t, kappa[i] * t_lo[0])),
                 alpha[i] * min(hi[0], max(kappa[i] * t, kappa[i] * t_lo[0]))) for i in range(n)]
        return float(np.sum(z) / n)

    assert t_hi[0] >= hi_bar[0] and t_lo[0] <= lo_bar[0]  # never below the announced share
    assert upper(t_hi[0]) <= hi_bar[0] + 1e-12
    every = float(np.sum(np.maximum(alpha * hi[0], alpha * lo[0])) / n)
    if every > hi_bar[0] + 1e-9:
        assert upper(t_hi[0] * (1 + 1e-6) + 1e-9) > hi_bar[0]  # tight: a little more is too much


@given(seed=st.integers(0, 2**31 - 1), theorem=st.sampled_from(["theorem2", "theorem3"]))
@settings(max_examples=60, deadline=None, derandomize=True)
def test_lemma_t_by_enumerating_the_vertices_of_the_own_boxes(seed: int, theorem: str) -> None:
    """Every corner of the own boxes (2^n per component) keeps every agent in [lo, hi] and the
    deep sum in the deep box: no interval arithmetic of common/control/bounds.py is used."""
    sc = from_dict(_tables(theorem, seed, n=4, deep_box=(0.5, 0.3)))
    boxes = check_guarantee(sc)
    kappa = sc.alpha / (sc.gamma * np.mean(sc.alpha**2 / sc.gamma))
    c = sc.constraints
    for own, lo, hi, lo_bar, hi_bar in ((boxes.own_x, c.x_min, c.x_max, c.xbar_min, c.xbar_max),
                                        (boxes.own_u, c.u_min, c.u_max, c.ubar_min, c.ubar_max)):
        b_lo, b_hi = own.of(kappa)
        assert (b_lo <= 0).all() and (b_hi >= 0).all()
        assert (b_lo >= lo - 1e-12).all() and (b_hi <= hi + 1e-12).all()
        a_lo, a_hi = boxes.own_x.of(kappa) if own is boxes.own_x else boxes.own_u.of(kappa)
        for j in range(lo.size):
            for corner in itertools.product(*[(b_lo[i, j], b_hi[i, j]) for i in range(sc.n)]):
                z = float(np.dot(sc.alpha, corner)) / sc.n
                assert lo_bar[j] - 1e-12 <= z <= hi_bar[j] + 1e-12


def test_tight_own_boxes_contain_the_announced_ones() -> None:
    tables = _tables("theorem3", 5, deep_box=(0.5, 0.3))
    tight = check_guarantee(from_dict({**tables, "rhc": {**tables["rhc"], "bounds": "tight"}}))
    ann = check_guarantee(from_dict({**tables, "rhc": {**tables["rhc"], "bounds": "announced"}}))
    sc = from_dict(tables)
    kappa = sc.alpha / (sc.gamma * np.mean(sc.alpha**2 / sc.gamma))
    larger = []
    for t_box, a_box in ((tight.own_x, ann.own_x), (tight.own_u, ann.own_u)):
        (tl, th), (al, ah) = t_box.of(kappa), a_box.of(kappa)
        assert (tl <= al).all() and (th >= ah).all()
        larger.append(bool((th > ah + 1e-9).any()))
    assert larger[0]  # strictly larger for the states, whose deep box binds some agents


def test_the_caps_travel_in_the_public_vector() -> None:
    sc = from_dict(_tables("theorem2", 3, deep_box=(0.5, 0.3)))
    st_ = structure_of(sc)
    v = st_.public_of_members(st_.members())
    st_.check_public(v)
    assert v.size == st_.public_size == 3 + sc.d_x + 2 * (sc.d_x + sc.d_u)
    np.testing.assert_array_equal(st_._public(v).caps, team_caps(sc, sc.alpha, sc.gamma))
    np.testing.assert_array_equal(public_of(sc).caps, st_._public(v).caps)


# ----------------------------------------------------------------------------- the guarantee


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), lam=st.floats(0.02, 0.9),
       deep_box=st.sampled_from([None, (1.2, 1.5), (0.5, 0.3), (0.3, 0.2)]),
       rounds=st.integers(0, 2))
@_MANY
def test_the_default_meets_every_constraint_of_problem2(theorem, seed, n, lam, deep_box,
                                                         rounds) -> None:
    """Random scenarios without rhc.bounds (binding state boxes, deep boxes down to 0.3 of the
    agent boxes, signed factors for theorem3, 0-2 coordination rounds): no QP is infeasible (an
    InfeasibleError would fail the run), no slack, and Problem 2 holds at every step."""
    sc = from_dict(_tables(theorem, seed, n=n, deep_box=deep_box, qbar=20.0 if deep_box else None,
                           rounds=rounds, **{"lambda": lam}))
    assert sc.rhc.bounds == "tight"
    res = simulate(sc, "decomposed")
    assert res.max_slack <= 1e-7
    assert res.max_violation <= 1e-9


# ----------------------------------------------------------------------------- rounds


@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 6))
@settings(max_examples=200, deadline=None, derandomize=True)
def test_lemma_r_the_next_boxes_keep_the_deep_box(seed: int, n: int) -> None:
    """Plans whose deep sums are in D: every corner of the next boxes keeps every agent in
    [lo, hi] and the deep sum in D, and each box contains its agent's plan."""
    rng = np.random.default_rng(seed)
    alpha = rng.uniform(-1, 1, n)
    alpha[0] = 0.0 if n > 3 else alpha[0]  # an agent that does not move the deep sum
    gamma = np.abs(alpha) + rng.uniform(0.05, 1.0, n)
    kappa = alpha / (gamma * np.mean(alpha**2 / gamma))
    lo, hi = -rng.uniform(0.1, 2, 2), rng.uniform(0.1, 2, 2)
    lo_bar, hi_bar = -rng.uniform(0.2, 1, 2), np.array([rng.uniform(0.2, 1), np.inf])
    Z = rng.uniform(lo, hi, (n, 2)) * rng.uniform(0, 1, (n, 1))
    S = (alpha[:, None] * Z).sum(0) / n
    Z *= np.minimum(1.0, np.minimum(hi_bar / np.maximum(S, 1e-300), lo_bar / np.minimum(S, -1e-300))
                    )[None, :].clip(0, 1)  # scale the plans into D
    assert ((alpha[:, None] * Z).sum(0) / n <= hi_bar).all()
    b_lo, b_hi = next_boxes(alpha, kappa, Z, lo, hi, lo_bar, hi_bar, 1.0)
    assert (b_lo <= Z).all() and (b_hi >= Z).all()
    assert (b_lo >= lo).all() and (b_hi <= hi).all()
    for j in range(2):
        if not np.isfinite(hi_bar[j]):
            continue
        for corner in itertools.product(*[(b_lo[i, j], b_hi[i, j]) for i in range(n)]):
            z = float(np.dot(alpha, corner)) / n
            assert lo_bar[j] - 1e-12 <= z <= hi_bar[j] + 1e-12


def test_rounds_close_part_of_the_gap_where_the_deep_box_binds() -> None:
    """Measured, not promised: on this seed two rounds lower the cost (docs/split.md's table)."""
    tables = _tables("theorem2", 3, n=8, deep_box=(0.5, 0.3), qbar=20.0, **{"lambda": 0.02})
    costs = []
    for rounds in (0, 2):
        res = simulate(from_dict({**tables, "rhc": {**tables["rhc"], "rounds": rounds}}))
        assert res.max_violation <= 1e-9 and res.max_slack <= 1e-7
        costs.append(res.cost)
    assert costs[1] < costs[0]


# ----------------------------------------------------------------------------- sub-populations


def _populated(theorem: str, seed: int, S: int, n: int, **rhc: Any) -> dict[str, Any]:
    """``_tables`` split into S sub-populations with their own stable (A, I) and Q, R."""
    t = _tables(theorem, seed, n=n)
    rng = np.random.default_rng(seed + 7)
    d = len(t["dynamics"]["A"])
    t["populations"] = []
    for s in range(S):
        q, _ = np.linalg.qr(rng.standard_normal((d, d)))
        M = rng.standard_normal((d, d))
        t["populations"].append({"name": f"p{s}", "A": (rng.uniform(0.4, 0.9) * q).tolist(),
                                 "B": np.eye(d).tolist(), "Q": (M @ M.T / d + 0.2 * np.eye(d)).tolist(),
                                 **({"agents": n // S} if s < S - 1 else {})})
    t["rhc"] = {"H": 4, **rhc}
    return t


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), S=st.integers(1, 3), n=st.integers(3, 7),
       lam=st.floats(0.02, 0.9))
@settings(max_examples=80, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
def test_the_sub_populations_default_meets_every_constraint(theorem, seed, S, n, lam) -> None:
    """As for the base model, with 0-2 coordination rounds over all agents of all populations."""
    from deepteams.common.model.population_laws import simulate_populations

    sc = from_dict(_populated(theorem, seed, S, n, rounds=seed % 3, **{"lambda": lam}))
    assert sc.rhc.bounds == "tight"
    res = simulate_populations(sc)
    assert res.max_slack <= 1e-7
    assert res.max_violation <= 1e-9


def test_three_populations_within_five_percent_of_their_centralized_rhc() -> None:
    """Measured: the announced split is +14.8 % and +2.4 % over the oracle on these two
    scenarios (the paper's lambda = 0.5); the default (tight, with the price) is within 0.1 %."""
    from deepteams.common.model.population_laws import simulate_populations

    for theorem, seed in (("theorem2", 1), ("theorem3", 3)):
        tables = _populated(theorem, seed, 3, 9, **{"lambda": 0.5})
        tables["team"]["T"] = 20
        tables["cost"]["s"] = (np.array(tables["cost"]["s"])[np.arange(20) % 10]).tolist()
        sc = from_dict(tables)
        new, cen = simulate_populations(sc), simulate_populations(sc, "centralized")
        assert new.max_violation <= 1e-9 and cen.max_violation <= 1e-9
        assert new.cost <= 1.05 * cen.cost, (theorem, seed, new.cost / cen.cost)


# ----------------------------------------------------------------------------- the gaps


def test_the_default_is_within_the_issues_targets_of_centralized() -> None:
    """example1-constrained within 2 %, Theorem-2/3 scenarios (deep boxes 1.2 / 1.5 times the agent
    boxes, the paper's lambda = 0.5 kept) within 1 % of the centralized RHC."""
    text = load("example1-constrained").source.replace('bounds = "announced"\n', "")
    text = text.replace("lambda = 0.1\n", "")
    from deepteams.common.model.scenario import load_text

    sc = load_text(text, name="example1-constrained")
    assert sc.rhc.bounds == "tight"
    new, cen = simulate(sc), simulate(sc, "centralized")
    assert new.max_violation == 0.0 and new.cost <= 1.02 * cen.cost
    for theorem in ("theorem2", "theorem3"):
        for seed in range(3):
            t = random_tables(np.random.default_rng(seed), n=10, T=20, H=5, constrained=theorem,
                              recursively_feasible=True)
            del t["rhc"]["bounds"]  # lambda = 0.5 stays
            sc = from_dict(t)
            new, cen = simulate(sc), simulate(sc, "centralized")
            assert new.max_violation <= 1e-9
            assert new.cost <= 1.01 * cen.cost, (theorem, seed, new.cost / cen.cost)



@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
def test_where_the_deep_box_binds_the_default_is_within_five_percent(theorem: str) -> None:
    """The gap table's worst deep-binding rows (seed 3: deep state box at half the agent box,
    deep action box at 0.3, Qbar = 20 I, no [rhc] table): +4.9 % and +2.2 % without rounds,
    +2.5 % and +1.3 % with one (docs/split.md); the announced split (lambda 0.1) was +25 %."""
    t = random_tables(np.random.default_rng(3), n=10, T=20, H=5, constrained=theorem,
                      recursively_feasible=True)
    c = t["constraints"]
    for var, f in (("x", 0.5), ("u", 0.3)):
        c[f"{var}bar_min"] = [f * v for v in c[f"{var}_min"]]
        c[f"{var}bar_max"] = [f * v for v in c[f"{var}_max"]]
    t["cost"]["Qbar"] = (20.0 * np.eye(2)).tolist()
    del t["rhc"]
    sc = from_dict(t)
    new, cen = simulate(sc), simulate(sc, "centralized")
    assert new.max_violation <= 1e-9 and new.max_slack <= 1e-7
    assert new.cost <= 1.05 * cen.cost, new.cost / cen.cost
    one = simulate(from_dict({**t, "rhc": {"rounds": 1}}))
    assert one.max_violation <= 1e-9 and one.cost < new.cost


def test_rounds_are_refused_where_they_do_not_run() -> None:
    """With the paper's splits (no own boxes to share), and by the distributed runtime."""
    from deepteams.common.errors import ConfigError
    from deepteams.common.model.scenario import load_text

    with pytest.raises(ConfigError, match="rhc.rounds"):
        from_dict(_tables("theorem2", 1, bounds="theorem2", rounds=1))
    for sc in (from_dict(_tables("theorem2", 1, rounds=1)),
               load_text(load("leader-follower-constrained").source.replace("[rhc]", "[rhc]\nrounds = 1"))):
        with pytest.raises(ConfigError, match="rhc.rounds"):  # the runtime does not run rounds
            structure_of(sc).check_runtime("broadcast", "decomposed")


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), lam=st.floats(0.02, 0.9))
@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
def test_the_default_keeps_the_action_boxes_for_any_dynamics(theorem, seed, n, lam) -> None:
    """Random (often unstable) plants without state boxes, deep action box at 0.3 of the agents':
    every action box is nonempty whatever the plan and the price, and the projection on the own
    box makes Problem 2's action constraints exact."""
    t = random_tables(np.random.default_rng(seed), n=n, T=8, H=4, lam=lam, constrained=theorem)
    c = t["constraints"]
    for key in ("x_min", "x_max", "xbar_min", "xbar_max"):
        c.pop(key)
    c["ubar_min"], c["ubar_max"] = [0.3 * v for v in c["u_min"]], [0.3 * v for v in c["u_max"]]
    del t["rhc"]["bounds"]
    res = simulate(from_dict(t))
    assert res.max_slack == 0.0
    assert res.max_violation <= 1e-15


@pytest.mark.parametrize("theorem", ["theorem2", "theorem3"])
def test_with_loose_boxes_the_default_is_the_lq_optimum(theorem: str) -> None:
    """No box binds and H = T - 1: the price is zero to rounding and the tight split is the
    unconstrained decomposition, the LQ optimum of Theorem 1 (Remark after Theorem 3)."""
    t = _tables(theorem, 4, n=5)
    t["rhc"]["H"] = t["team"]["T"] - 1
    t["constraints"] = {k: [1e3 * np.sign(v) for v in side] for k, side in t["constraints"].items()}
    sc = from_dict(t)
    assert sc.rhc.bounds == "tight"
    rhc = simulate(sc)
    lq = simulate(sc.replace(constraints=None))
    assert rhc.cost == pytest.approx(lq.cost, rel=1e-9)
    np.testing.assert_allclose(rhc.u, lq.u, atol=1e-7)
