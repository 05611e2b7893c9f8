"""Sub-populations, one agent at a time: what the distributed runtime computes (Section 4A).

The oracle is simulate_populations (vectorized over all agents in one process): agent i's
PopulationAgentController, fed its private data, the public parameters the cloud server
computes from the registrations and the S deep states, must give the same trajectories.
"""

from __future__ import annotations

import dataclasses
import tomllib
from typing import Any

import numpy as np
import pytest

from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.generate import random_tables
from deepteams.common.model.noise import team_noise
from deepteams.common.model.population_laws import (
    PopulationAgentController,
    population_boxes,
    public_boxes,
    simulate_populations,
)
from deepteams.common.model.populations import (
    PopulationPublic,
    parse_populations,
    population_cost,
    population_deep,
    population_public,
    population_violation,
    runtime_model,
    with_population_factors,
)
from deepteams.common.model.scenario import Scenario, from_dict, load
from deepteams.common.structures import structure_of


def _spd(rng: np.random.Generator, d: int, lo: float) -> list[list[float]]:
    M = rng.standard_normal((d, d))
    return (M @ M.T / d + lo * np.eye(d)).tolist()


def _random(seed: int, S: int, **kw: Any) -> Scenario:
    """A random scenario split into S populations with their own A, B, Q, R and factors."""
    rng = np.random.default_rng(seed)
    tables = random_tables(rng, **kw)
    n, d_x = tables["team"]["n"], len(tables["dynamics"]["A"])
    d_u = len(tables["dynamics"]["B"][0])
    sizes = np.diff(np.concatenate([[0], np.sort(rng.choice(np.arange(1, n), S - 1, replace=False)), [n]]))
    pops = []
    for s, m in enumerate(sizes):
        if kw.get("recursively_feasible"):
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
    return from_dict(tables)


def _announced(sc: Scenario, bounds: str = "announced") -> Scenario:
    return sc.replace(rhc=dataclasses.replace(sc.rhc, bounds=bounds, lam=0.1))


def _per_agent(sc: Scenario):
    """The runtime's arithmetic in one process: n controllers, public data and S deep states only."""
    model = parse_populations(sc)
    public = population_public(model, model.alpha, model.gamma, sc.r)  # from the "registrations"
    n, T = sc.n, sc.T
    ctrls = [PopulationAgentController(sc, model, public, i, float(model.alpha[i]),
                                       float(model.gamma[i]), sc.r[i]) for i in range(n)]
    x = np.empty((T, n, sc.d_x))
    u = np.zeros((T, n, sc.d_u))
    w = team_noise(sc.seed, n, T, sc.d_x, sc.noise_std)
    x[0] = sc.x0
    slack = 0.0
    for k in range(T):
        X = population_deep(model.of, model.S, model.alpha[:, None] * x[k])  # what the server sends
        for i, c in enumerate(ctrls):
            u[k, i] = c.agent_action(k, x[k, i], X)
            slack = max(slack, c.last_slack)
        if k < T - 1:  # the plants exactly as simulate_populations steps them (the controller is tested)
            for p in model.pops:
                i = p.members
                x[k + 1, i] = x[k, i] @ p.A.T + u[k, i] @ p.B.T + w[k, i]
    return x, u, slack


CASES = {
    "leader-follower": lambda: load("leader-follower", overrides={"team.n": 7}),
    "leader-follower-constrained": lambda: load("leader-follower-constrained", overrides={"team.n": 7}),
    "S=3 noisy d_x!=d_u": lambda: _random(7, 3, n=8, T=12, d_x=3, d_u=2, noise_std=0.05),
    "S=2 theorem2": lambda: _random(2001, 2, n=6, T=8, H=4, constrained="theorem2",
                                    recursively_feasible=True),
    "S=3 theorem3": lambda: _random(3002, 3, n=7, T=8, H=4, constrained="theorem3",
                                    recursively_feasible=True),
    "leader-follower-constrained theorem2": lambda: load(
        "leader-follower-constrained",
        overrides={"team.n": 7, "rhc.bounds": "theorem2", "rhc.lambda": 0.5}),
    "S=2 announced": lambda: _announced(_random(2001, 2, n=6, T=8, H=4, constrained="theorem2",
                                                recursively_feasible=True)),
    "S=3 announced theorem3": lambda: _announced(_random(3002, 3, n=7, T=8, H=4,
                                                         constrained="theorem3",
                                                         recursively_feasible=True)),
    # The tight split (the price of the global plan in every local problem).
    "S=3 tight theorem3": lambda: _announced(_random(3002, 3, n=7, T=8, H=4, constrained="theorem3",
                                                     recursively_feasible=True), "tight"),
    "leader-follower-constrained tight": lambda: load(
        "leader-follower-constrained", overrides={"team.n": 7, "rhc.bounds": "tight"}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_per_agent_controllers_reproduce_the_vectorized_solver(case: str) -> None:
    sc = CASES[case]()
    ref = simulate_populations(sc, "decomposed")
    x, u, slack = _per_agent(sc)
    np.testing.assert_allclose(x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-12)
    assert slack == pytest.approx(ref.max_slack, abs=1e-12)


def test_public_parameters_from_registrations_are_the_models_bits() -> None:
    sc = _random(5, 3, n=9, T=5, constrained="theorem3", H=3, recursively_feasible=True)
    model = parse_populations(sc)
    pub = population_public(model, model.alpha, model.gamma, sc.r)
    assert np.array_equal(pub.mu, model.mu)
    assert np.array_equal(pub.rbar, model.deep(sc.r))
    for s, p in enumerate(model.pops):
        assert pub.kappa_abs[s] == np.abs(model.kappa[p.members]).max()
        for i in p.members:
            assert pub.kappa(s, model.alpha[i], model.gamma[i]) == model.kappa[i]
    back = PopulationPublic.from_vector(tuple(pub.to_vector()), sc.n, model.S, sc.d_x)
    for name in ("mu", "rbar", "kappa_min", "kappa_max"):
        assert np.array_equal(getattr(back, name), getattr(pub, name)), name
    assert (back.alpha_abs, back.alpha_pos, back.alpha_neg) == (pub.alpha_abs, pub.alpha_pos, pub.alpha_neg)
    a, b = population_boxes(sc, model), public_boxes(sc, back)
    for name in ("local_x", "local_u", "global_x", "global_u"):
        for lo_hi in range(2):
            assert np.array_equal(getattr(a, name)[lo_hi], getattr(b, name)[lo_hi]), name


def test_sub_population_deep_states_sum_to_the_deep_state() -> None:
    sc = load("leader-follower", overrides={"team.n": 7})
    model = parse_populations(sc)
    X = population_deep(model.of, model.S, model.alpha[:, None] * sc.x0)
    assert np.array_equal(X, model.deep(sc.x0))
    np.testing.assert_allclose(X.sum(axis=0), model.alpha @ sc.x0 / sc.n, atol=1e-15)
    np.testing.assert_allclose(X[0], 10.0 * sc.x0[0] / sc.n, atol=1e-15)  # the leader alone


# S = 2 populations in R^2: [S, (mu, kappa_min, kappa_max, rbar_1, rbar_2) x 2, three sums].
GOOD = (2.0, 0.5, 1.0, 1.0, 0.1, 0.2, 0.5, 1.1, 1.2, -0.3, 0.4, 1.5, 1.5, 0.0)


def _bad(index: int, value: float) -> tuple:
    v = list(GOOD)
    v[index] = value
    return tuple(v)


@pytest.mark.parametrize(("vector", "match"), [
    (GOOD[:-1], "expected 14 numbers for S = 2"),
    (GOOD + (0.0,), "expected 14 numbers"),
    (_bad(0, 3.0), r"found 14 \(S = 3\)"),
    (_bad(4, np.inf), "finite"),
    (_bad(1, -0.5), "mu_s >= 0"),
    (_bad(2, 2.0), "kappa_min <= kappa_max"),
])
def test_public_vector_is_validated(vector: tuple, match: str) -> None:
    assert PopulationPublic.from_vector(GOOD, 7, 2, 2).rbar.tolist() == [[0.1, 0.2], [-0.3, 0.4]]
    with pytest.raises(ProtocolError, match=match):
        PopulationPublic.from_vector(vector, 7, 2, 2)


def test_the_structures_cost_and_violation_are_the_population_versions() -> None:
    sc = load("leader-follower-constrained", overrides={"team.n": 7, "team.T": 12})
    res = simulate_populations(sc)
    model = parse_populations(sc)
    st = structure_of(sc)
    assert st.cost(res.x, res.u) == population_cost(sc, model, res.x, res.u) == res.cost
    u = res.u.copy()
    u[3, 2, 0] = 0.25  # 0.15 beyond u_max
    assert st.violation(res.x, u) == population_violation(sc, model, res.x, u)
    assert st.violation(res.x, u) == pytest.approx(0.15)


def test_with_population_factors_keeps_the_model_and_sets_the_factors() -> None:
    sc = load("leader-follower", overrides={"team.n": 7})
    eff = with_population_factors(sc)
    assert eff.alpha[0] == 10.0 and eff.gamma[0] == 10.0 and (eff.alpha[1:] == 1.0).all()
    assert np.array_equal(eff.for_phase(0).alpha, eff.alpha)
    a, b = parse_populations(sc), parse_populations(eff)
    for name in ("of", "alpha", "gamma", "mu", "kappa"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert simulate_populations(eff).cost == simulate_populations(sc).cost


def test_runtime_refuses_factors_that_change_mid_run() -> None:
    text = (load("leader-follower").source.replace('alpha = 10.0\n', '')
            + '\n[[attacks]]\nkind = "physical"\nagents = [3]\ndefence = "protected"\nrho = 0.9\n'
            + 'start = 10\nend = 20\n')
    sc = from_dict(tomllib.loads(text))
    assert len(sc.phase_starts) > 1
    with pytest.raises(ConfigError, match="change mid-run"):
        runtime_model(sc)
