"""Sub-populations (Section 4A): the S + 1 decomposition against the joint LQ over all agents."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from deepteams.common.errors import ConfigError
from deepteams.common.model.generate import random_tables
from deepteams.common.model.population_laws import (
    JointPopulationLQ,
    population_boxes,
    simulate_populations,
)
from deepteams.common.model.populations import (
    parse_populations,
)
from deepteams.common.model.scenario import from_dict, load


def _spd(rng: np.random.Generator, d: int, lo: float) -> list[list[float]]:
    M = rng.standard_normal((d, d))
    return (M @ M.T / d + lo * np.eye(d)).tolist()


def _with_populations(tables: dict[str, Any], rng: np.random.Generator, S: int,
                      stable: bool = False) -> dict[str, Any]:
    """Split the agents into S populations with their own A, B, Q, R (counts, the last takes the rest)."""
    n = tables["team"]["n"]
    d_x = len(tables["dynamics"]["A"])
    d_u = len(tables["dynamics"]["B"][0])
    cuts = np.sort(rng.choice(np.arange(1, n), S - 1, replace=False)) if S > 1 else np.array([], int)
    sizes = np.diff(np.concatenate([[0], cuts, [n]]))
    pops = []
    for s, m in enumerate(sizes):
        if stable:
            Qo, _ = np.linalg.qr(rng.standard_normal((d_x, d_x)))
            A, B = (rng.uniform(0.3, 0.95) * Qo).tolist(), np.eye(d_x).tolist()
        else:
            A = (np.eye(d_x) + 0.3 * rng.standard_normal((d_x, d_x))).tolist()
            B = rng.standard_normal((d_x, d_u)).tolist()
        table = {"name": f"p{s}", "A": A, "B": B, "Q": _spd(rng, d_x, 0.1), "R": _spd(rng, d_u, 0.5)}
        if s < S - 1:
            table["agents"] = int(m)
        pops.append(table)
    tables["populations"] = pops
    return tables


def _random(seed: int, S: int, **kw: Any):
    rng = np.random.default_rng(seed)
    tables = random_tables(rng, **kw)
    return from_dict(_with_populations(tables, rng, S, stable=kw.get("recursively_feasible", False)))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("S", [1, 2, 3])
def test_decomposed_equals_joint_optimum(seed: int, S: int) -> None:
    sc = _random(100 * S + seed, S, n=7, T=10, d_x=2, d_u=2)
    model = parse_populations(sc)
    assert model.S == S
    mu = model.mu
    assert np.all(np.abs(mu * sc.n / np.bincount(model.of) - 1.0) > 1e-3)  # heterogeneous factors
    dec = simulate_populations(sc, "decomposed")
    cen = simulate_populations(sc, "centralized")
    assert dec.extra["global_size"] == S * sc.d_x
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    np.testing.assert_allclose(dec.u, cen.u, atol=1e-9)
    np.testing.assert_allclose(dec.x, cen.x, atol=1e-9)


@pytest.mark.parametrize("dims", [(3, 1), (1, 2)])
def test_decomposed_equals_joint_optimum_other_dimensions_and_noise(dims: tuple[int, int]) -> None:
    d_x, d_u = dims
    sc = _random(7, 3, n=8, T=9, d_x=d_x, d_u=d_u, noise_std=0.2)
    dec, cen = simulate_populations(sc, "decomposed"), simulate_populations(sc, "centralized")
    np.testing.assert_allclose(dec.x, cen.x, atol=1e-9)
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)


def test_joint_oracle_is_the_open_loop_least_squares_optimum() -> None:
    """The oracle itself against an independent batch solve over the whole trajectory."""
    sc = _random(3, 2, n=5, T=6, d_x=2, d_u=2)
    model = parse_populations(sc)
    n, T, d_x, d_u = sc.n, sc.T, sc.d_x, sc.d_u
    from deepteams.common.model.populations import population_cost

    def rollout(U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.zeros((T, n, d_u))
        u[:-1] = U.reshape(T - 1, n, d_u)
        x = np.empty((T, n, d_x))
        x[0] = sc.x0
        for k in range(T - 1):
            for p in model.pops:
                i = p.members
                x[k + 1, i] = x[k, i] @ p.A.T + u[k, i] @ p.B.T
        return x, u

    m = (T - 1) * n * d_u
    cost = lambda U: population_cost(sc, model, *rollout(U))  # noqa: E731
    c0 = cost(np.zeros(m))
    E = np.eye(m)
    g = np.array([(cost(E[j]) - cost(-E[j])) / 2 for j in range(m)])
    H = np.array([[cost(E[j] + E[l]) - cost(E[j]) - cost(E[l]) + c0 for l in range(m)] for j in range(m)])
    U = np.linalg.solve(H, -g)  # the cost is exactly quadratic in U
    best = cost(U)
    res = simulate_populations(sc, "centralized")
    assert res.cost == pytest.approx(best, rel=1e-9)
    assert JointPopulationLQ(sc, model).gains.P.shape[1] == n * d_x


def test_leader_follower_builtin() -> None:
    sc = load("leader-follower")
    model = parse_populations(sc)
    assert [p.name for p in model.pops] == ["leader", "followers"]
    assert model.pops[0].members.tolist() == [0]
    dec = simulate_populations(sc, "decomposed")
    cen = simulate_populations(sc, "centralized")
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)
    assert dec.extra["global_size"] == 2 * sc.d_x  # two populations, whatever n is
    np.testing.assert_allclose(dec.xbar[-1], sc.s[-1], atol=0.05)  # the center reaches the target
    big = load("leader-follower", overrides={"team.n": 200})
    assert simulate_populations(big).extra["global_size"] == 2 * sc.d_x


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("S", [2, 3])
@pytest.mark.parametrize("bounds", ["theorem2", "theorem3"])
def test_rhc_keeps_every_constraint(seed: int, S: int, bounds: str) -> None:
    sc = _random(1000 * S + seed, S, n=6, T=8, H=4, constrained=bounds, recursively_feasible=True)
    res = simulate_populations(sc, "decomposed")
    assert res.max_slack <= 1e-7  # every local and global QP stayed feasible...
    assert res.max_violation <= 1e-7  # ...so every agent and the deep state and action meet Problem 2


@pytest.mark.parametrize("seed", range(4))
def test_rhc_action_constraints_hold_for_any_dynamics(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tables = random_tables(rng, n=6, T=8, H=4, constrained="theorem2")
    for key in ("x_min", "x_max", "xbar_min", "xbar_max"):
        tables["constraints"].pop(key)
    sc = from_dict(_with_populations(tables, rng, 3))
    res = simulate_populations(sc)
    assert res.max_slack == 0.0 and res.max_violation <= 1e-8
    u_max = np.array(tables["constraints"]["u_max"])
    assert np.abs(res.u).max() > 0.5 * u_max.min()  # some action constraint is active


def test_rhc_with_full_horizon_and_inactive_constraints_is_the_lq_optimum() -> None:
    rng = np.random.default_rng(5)
    tables = _with_populations(random_tables(rng, n=6, T=10), rng, 2)
    lq = simulate_populations(from_dict(tables))
    tables["constraints"] = {"u_min": [-1e3] * 2, "u_max": [1e3] * 2}
    tables["rhc"] = {"H": 10, "lambda": 0.5}
    rhc = simulate_populations(from_dict(tables))
    np.testing.assert_allclose(rhc.x, lq.x, atol=1e-6)
    assert rhc.cost == pytest.approx(lq.cost, rel=1e-8)


def test_boxes_scale_with_the_population_share() -> None:
    sc = _random(11, 2, n=6, T=5, H=3, constrained="theorem2", recursively_feasible=True)
    model = parse_populations(sc)
    boxes = population_boxes(sc, model)
    d = sc.d_x
    g_hi = boxes.global_x[1].reshape(2, d)
    for s, p in enumerate(model.pops):
        np.testing.assert_allclose(np.abs(model.kappa[p.members]).max() * g_hi[s] / (1 - sc.rhc.lam),
                                   boxes.local_x[1] / sc.rhc.lam)


def _base(n: int = 4) -> dict[str, Any]:
    return {
        "team": {"n": n, "T": 5}, "dynamics": {"A": 1.0, "B": 1.0},
        "cost": {"Q": 1.0, "R": 1.0, "Qbar": 1.0, "s": [1.0, 1.0]},
        "agents": {"x0": [[0.0, 0.0]] * n},
    }


@pytest.mark.parametrize(("pops", "field"), [
    ([{"agents": [0, 1]}, {"agents": [1, 2, 3]}], "populations[1].agents"),
    ([{"agents": 2}, {"agents": 1}], "populations"),
    ([{}, {}], "populations[1].agents"),
    ([{"agents": 9}], "populations[0].agents"),
    ([{"R": [[1.0, 0.0], [0.0, -1.0]]}], "populations[0].R"),
    ([{"B": [[1.0], [0.0], [0.0]]}], "populations[0].B"),
    ([{"colour": "red"}], "populations[0].colour"),
    ([{"gamma": 0.0}], "populations[0].gamma"),
    ([{"agents": 1, "alpha": 0.0}, {"alpha": 0.0}], "agents.alpha"),
])
def test_invalid_tables_name_the_field(pops: list[dict], field: str) -> None:
    tables = _base()
    tables["dynamics"] = {"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0, 0.0], [0.0, 1.0]]}
    tables["cost"] = {"Q": [1.0, 1.0], "R": [1.0, 1.0], "Qbar": [1.0, 1.0], "s": [1.0, 1.0]}
    tables["populations"] = pops
    with pytest.raises(ConfigError) as exc:
        parse_populations(from_dict(tables))
    assert exc.value.field == field
