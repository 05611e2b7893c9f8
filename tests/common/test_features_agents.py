"""Multiple features and soft structural constraints, one agent at a time (Section 4B).

The oracle is the vectorized :class:`Decomposition` (simulate_features / simulate_structural):
agent i's FeatureAgentController, fed its own (F_i, gamma_i, r_i), the aggregates the cloud
server computes from the registrations and the f feature deep states it broadcasts every step,
must give the same trajectories.
"""

from __future__ import annotations

import tomllib
from typing import Any

import numpy as np
import pytest

from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.features import (
    Decomposition,
    FeatureAgentController,
    FeaturePublic,
    feature_deep,
    feature_public,
)
from deepteams.common.model.generate import random_tables
from deepteams.common.model.noise import team_noise
from deepteams.common.model.scenario import Scenario, from_dict, load
from deepteams.common.model.structural import runtime_problem
from deepteams.common.simulate import simulate
from deepteams.common.structures import structure_of


def _random_features(seed: int) -> Scenario:
    """Heterogeneous gamma, two non-orthogonal factor sets, a weighted cohesive graph, noise."""
    rng = np.random.default_rng(seed)
    n, T, d = 6, 9, 2
    tables = random_tables(rng, n=n, T=T, d_x=d, d_u=d, noise_std=0.05)
    tables["agents"]["gamma"] = rng.uniform(0.5, 2.0, n).tolist()
    sets = []
    for j in range(2):
        M = rng.standard_normal((d, d))
        sets.append({"name": f"f{j}", "alpha": rng.uniform(-1, 1, n).tolist(), "Qbar": (M @ M.T).tolist(),
                     "s": rng.uniform(-2, 2, d).tolist()})
    tables["features"] = {"sets": sets, "k": 3,
                          "cohesive": {"graph": [[0, 1, 2.0], [1, 2], [2, 3], [4, 5, 0.5]], "weight": 1.5}}
    return from_dict(tables)


def _random_structural(seed: int) -> Scenario:
    """A directed weighted graph, H0 != 0, and a cohesive term beside the soft constraints."""
    rng = np.random.default_rng(seed)
    n, T, d = 6, 8, 2
    tables = random_tables(rng, n=n, T=T, d_x=d, d_u=d)
    tables["agents"]["gamma"] = rng.uniform(0.5, 2.0, n).tolist()
    tables["features"] = {"cohesive": {"graph": "path", "weight": 0.5}}
    tables["structural"] = {
        "k": 2,
        "actions": {"graph": "ring", "gain": -0.3, "weight": 2.0,
                    "H0": (0.1 * rng.standard_normal((d, d))).tolist()},
        "dynamics": {"graph": [[0, 1], [1, 2, 2.0], [3, 0], [2, 3]], "directed": True,
                     "operator": "adjacency", "gain": 0.4, "weight": 1.5},
    }
    return from_dict(tables)


CASES: dict[str, Any] = {
    "cohesive": lambda: load("cohesive", overrides={"team.n": 7}),
    "structural": lambda: load("structural", overrides={"team.n": 6}),
    "random-features": lambda: _random_features(1),
    "random-structural": lambda: _random_structural(2),
}


def _per_agent(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The distributed runtime in one process: n controllers, the server's aggregates in agent order."""
    prob = runtime_problem(sc)
    F = prob.features()[0]
    public = FeaturePublic.from_vector(tuple(feature_public(F, sc.gamma, sc.r).to_vector()),
                                       sc.n, F.shape[1], sc.d_x)  # what Params carries
    ctrls = [FeatureAgentController(prob, public, F[i], sc.gamma[i], sc.r[i]) for i in range(sc.n)]
    x = np.empty((sc.T, sc.n, sc.d_x))
    u = np.zeros((sc.T, sc.n, sc.d_u))
    w = team_noise(sc.seed, sc.n, sc.T, sc.d_x, sc.noise_std)
    x[0] = sc.x0
    for k in range(sc.T):
        X = feature_deep(np.stack([np.outer(F[i], x[k, i]) for i in range(sc.n)]))
        u[k] = np.stack([c.agent_action(k, x[k, i], X) for i, c in enumerate(ctrls)])
        if k < sc.T - 1:
            x[k + 1] = x[k] @ sc.A.T + u[k] @ sc.B.T + w[k]
    return x, u


@pytest.mark.parametrize("case", list(CASES))
def test_per_agent_controllers_reproduce_the_vectorized_solver(case: str) -> None:
    sc = CASES[case]()
    ref = simulate(sc, "decomposed")  # simulate_features / simulate_structural
    x, u = _per_agent(sc)
    assert np.abs(ref.u).max() > 1e-3  # the controllers do something
    np.testing.assert_allclose(x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-12)


def test_feature_deep_states_are_the_factor_averages() -> None:
    sc = _random_features(3)
    F = runtime_problem(sc).features()[0]
    X = feature_deep(F[:, :, None] * sc.x0[:, None, :])
    np.testing.assert_allclose(X, F.T @ sc.x0 / sc.n, atol=1e-14)
    np.testing.assert_allclose(X[0], sc.alpha @ sc.x0 / sc.n, atol=1e-14)  # feature 0 is alpha


def test_the_decomposition_is_built_from_the_public_aggregates_only() -> None:
    sc = _random_structural(4)
    prob = runtime_problem(sc)
    dec = Decomposition(prob)
    F = prob.features()[0]
    pub = feature_public(F, sc.gamma, sc.r)
    np.testing.assert_allclose(pub.M, (F / sc.gamma[:, None]).T @ F / sc.n, atol=0)
    for i in range(sc.n):  # each agent's rows of the gamma-orthonormal basis E
        mine = FeatureAgentController(prob, pub, F[i], sc.gamma[i], sc.r[i])
        np.testing.assert_allclose(np.hstack(mine.E)[0], dec.E[i], rtol=0, atol=1e-13)
    E = dec.E
    np.testing.assert_allclose(E.T @ (sc.gamma[:, None] * E) / sc.n, np.eye(E.shape[1]), atol=1e-10)


G2 = (2.0, 1.0, 0.5, 0.5, 2.0, 0.1, 0.2, -0.3, 0.4)  # f = 2, M (2 x 2), FR (2 x 2)


@pytest.mark.parametrize(("vector", "match"), [
    (G2[:-1], "expected 9 numbers for f = 2"),
    ((3.0, *G2[1:]), r"found 9 \(f = 3\)"),
    ((*G2[:4], np.nan, *G2[5:]), "finite"),
    ((2.0, 1.0, 0.5, -0.5, *G2[4:]), "not symmetric"),
])
def test_public_vector_is_validated(vector: tuple, match: str) -> None:
    pub = FeaturePublic.from_vector(G2, 7, 2, 2)
    assert pub.FR.tolist() == [[0.1, 0.2], [-0.3, 0.4]] and pub.M.tolist() == [[1.0, 0.5], [0.5, 2.0]]
    with pytest.raises(ProtocolError, match=match):
        FeaturePublic.from_vector(vector, 7, 2, 2)


def test_the_structure_aggregates_each_agents_own_row_into_the_feature_deep_states() -> None:
    """What the server computes from the agents' contributions c_i x_i' (c_i = F_i, own row)."""
    sc = load("cohesive", overrides={"team.n": 7})
    st = structure_of(sc)
    F = st.prob.features()[0]
    contrib = np.stack([st.contribution(st.member(i), sc.x0[i]) for i in range(sc.n)])
    assert contrib.shape == (sc.n, F.shape[1], sc.d_x)
    np.testing.assert_allclose(st.aggregate(contrib), F.T @ sc.x0 / sc.n, rtol=0, atol=1e-15)
    assert np.array_equal(st.public_of_members(st.members()), feature_public(F, sc.gamma, sc.r).to_vector())


@pytest.mark.parametrize("name", ["cohesive", "structural"])
def test_the_structures_cost_is_the_true_feature_cost(name: str) -> None:
    sc = load(name, overrides={"team.n": 6, "team.T": 10})
    res = simulate(sc, "decomposed")
    assert structure_of(sc).cost(res.x, res.u) == pytest.approx(res.cost, rel=1e-14)


def test_runtime_refuses_factors_that_change_mid_run_and_constraints() -> None:
    text = (load("cohesive").source
            + '\n[[attacks]]\nkind = "physical"\nagents = [3]\ndefence = "protected"\nrho = 0.9\n'
            + 'start = 10\nend = 20\n')
    sc = from_dict(tomllib.loads(text))
    assert len(sc.phase_starts) > 1
    with pytest.raises(ConfigError, match="change mid-run"):
        runtime_problem(sc)
    tables = tomllib.loads(load("cohesive").source)
    tables["constraints"] = {"u_max": [0.1, 0.1], "u_min": [-0.1, -0.1]}
    with pytest.raises(ConfigError, match="Problem 1"):
        runtime_problem(from_dict(tables))
