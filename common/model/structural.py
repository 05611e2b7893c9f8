"""Soft structural constraints (Section 4B.2), reduced to dominant features.

Two terms, each a gamma-weighted soft constraint counted at the decision steps t = 1..T-1:

* actions:  (w/n) sum_i gamma_i |u_i - (H x)_i|^2,            H = I (x) H0 + h (G (x) K),
* dynamics: (w/n) sum_i gamma_i |x_{i,t+1} - (S x_t)_i|^2,    S = I (x) S0 + h (G (x) K),

with G an (n, n) graph matrix (adjacency or Laplacian, possibly directed). With a common
gamma_i = g these are g times the paper's (u - Hx)'(u - Hx) and (x_{t+1} - Sx_t)'(...); the
weighting by gamma_i is what keeps the agents' local parts identical (one local Riccati).

Both are e_i = M_x x_i + M_u u_i - h sum_k G_ik K x_k with (M_x, M_u) = (-H0, I) for actions
and (A - S0, B) for dynamics (x_{t+1} = A x_t + B u_t). Derivation: with Gamma = diag(gamma) and
the SVD Gamma^{1/2} G = sum_j sigma_j p_j v_j',

    (w/n) sum gamma_i |e_i|^2 = (1/n) sum gamma_i w |M_x x_i + M_u u_i|^2
        + sum_j [w h^2 sigma_j^2 |X^{b_j}|_{K'K} - 2 w h sigma_j (X^{a_j}' M_x' K + U^{a_j}' M_u' K) X^{b_j}]

over the features a_j = sqrt(n) Gamma^{1/2} p_j and b_j = sqrt(n) v_j (X^f = (1/n) sum_i f_i x_i).
The first part is local (Q += w M_x'M_x, R += w M_u'M_u, N += w M_x'M_u). Keeping the k largest
sigma_j is the same soft constraint with G replaced by its rank-k truncation
Gamma^{-1/2} sum_{j<=k} sigma_j p_j v_j' (so the truncated problem stays convex); at k = rank G it
is exact. The feature form is then decomposed by common/model/features.py (gamma-orthogonalization of
the 2k + 1 features, one global problem per coupled group).
"""

from __future__ import annotations

import numpy as np

from deepteams.common.errors import ConfigError
from deepteams.common.model.features import (
    feature_terms,
    problem_from_scenario,
    refuse_unsupported,
    simulate_team,
)
from deepteams.common.model.graphs import weighted
from deepteams.common.model.scenario import Scenario
from deepteams.common.model.tables import OPERATORS
from deepteams.common.model.team_problem import TeamProblem, Term, dominant
from deepteams.common.runtime.results import Result

__all__ = ["OPERATORS", "graph_operator", "soft_term", "structural_terms", "simulate_structural",
           "team_problem", "runtime_problem"]



def graph_operator(adjacency: np.ndarray, operator: str) -> np.ndarray:
    """G = A (adjacency) or G = D_out - A (row sums: (G x)_i = sum_k a_ik (x_i - x_k))."""
    if operator == "adjacency":
        return adjacency.copy()
    return np.diag(adjacency.sum(axis=1)) - adjacency


def soft_term(name: str, gamma: np.ndarray, T: int, G: np.ndarray, h: float, K: np.ndarray,
              Mx: np.ndarray, Mu: np.ndarray, weight: float, k: int | None) -> Term:
    """(w/n) sum_i gamma_i |Mx x_i + Mu u_i - h (G (x) K x)_i|^2 at t = 1..T-1, k dominant triplets."""
    n = gamma.size
    m, d_x = K.shape
    d_u = Mu.shape[1]

    def joint() -> dict[str, np.ndarray]:
        Wg = (weight / n) * np.kron(np.diag(gamma), np.eye(m))
        Ex = np.kron(np.eye(n), Mx) - h * np.kron(G, K)
        Eu = np.kron(np.eye(n), Mu)
        return dict(JQ=Ex.T @ Wg @ Ex, JR=Eu.T @ Wg @ Eu, JN=Ex.T @ Wg @ Eu, jq=np.zeros((T, n * d_x)),
                    const=np.zeros(T))

    Pm, sig, Vt = np.linalg.svd(np.sqrt(gamma)[:, None] * G)
    keep = dominant(sig, k) if h != 0 else np.array([], dtype=int)
    kk = keep.size
    F = np.hstack([np.sqrt(n) * np.sqrt(gamma)[:, None] * Pm[:, keep], np.sqrt(n) * Vt[keep].T])
    f = 2 * kk
    Qf = np.zeros((f * d_x, f * d_x))
    Nf = np.zeros((f * d_x, f * d_u))
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is Term's clear error
        for j, idx in enumerate(keep):
            a, b = slice(j * d_x, (j + 1) * d_x), slice((kk + j) * d_x, (kk + j + 1) * d_x)
            s = sig[idx]
            Qf[b, b] += weight * h * h * s * s * K.T @ K
            Qf[a, b] += -weight * h * s * Mx.T @ K
            Qf[b, a] += -weight * h * s * K.T @ Mx
            Nf[b, j * d_u:(j + 1) * d_u] += -weight * h * s * K.T @ Mu
    return Term(
        name=name, stages="decisions", joint=joint, Q=weight * Mx.T @ Mx, R=weight * Mu.T @ Mu,
        N=weight * Mx.T @ Mu, F=F, Qf=Qf, Rf=np.zeros((f * d_u, f * d_u)), Nf=Nf, qf=np.zeros((T, f * d_x)),
        labels=tuple(f"{name}:{side}{j}" for side in ("a", "b") for j in range(kk)), table="structural",
    )


def structural_terms(sc: Scenario, k: int | str | None = None) -> list[Term]:
    """Terms of ``[structural]`` (``actions``, ``dynamics``); k as in features.feature_terms."""
    table = sc.tables.structural
    if table is None:
        raise ConfigError("structural", "expected a [structural.actions] or [structural.dynamics] table")
    kk = table.k if k is None or k == "all" else int(k)
    terms = []
    for t in (table.actions, table.dynamics):
        if t is None:
            continue
        if t.side == "actions":
            Mx, Mu = -t.M0, np.eye(sc.d_u)
        else:
            Mx, Mu = sc.A - t.M0, sc.B
        adj = weighted(t.graph, sc.n, f"structural.{t.side}.graph", directed=t.directed)
        terms.append(soft_term(t.side, sc.gamma, sc.T, graph_operator(adj, t.operator), t.gain, t.K, Mx, Mu,
                               t.weight, kk))
    return terms


def _all_terms(sc: Scenario, k: int | str | None) -> list[Term]:
    return [*feature_terms(sc), *structural_terms(sc, k)]


def simulate_structural(sc: Scenario, method: str = "decomposed", k: int | str | None = None) -> Result:
    """Run a scenario with ``[structural]`` (and any ``[features]``); k: dominant singular triplets."""
    refuse_unsupported(sc, "[structural]")
    return simulate_team(problem_from_scenario(sc, _all_terms(sc, k)), method)


def terms_for_gap(sc: Scenario, k: int | str | None) -> list[Term]:
    """Builder for :func:`deepteams.common.model.features.cost_gap` over the structural truncation."""
    return _all_terms(sc, k)



def team_problem(sc: Scenario) -> TeamProblem:
    """The :class:`TeamProblem` that ``deepteams solve`` runs for ``[features]`` and/or ``[structural]``.

    The k of each table is the file's, as in simulate_features / simulate_structural.
    """
    has_structural = sc.tables.structural is not None
    refuse_unsupported(sc, "[structural]" if has_structural else "[features]")
    if has_structural:
        return problem_from_scenario(sc, _all_terms(sc, None))
    return problem_from_scenario(sc, feature_terms(sc))


def runtime_problem(sc: Scenario) -> TeamProblem:
    """:func:`team_problem` for the distributed runtime, which needs factors constant in time.

    The features (and the weights of the structural ones, from the SVD of Gamma^{1/2} G) are built
    from the scenario's factors; agents re-registering mid-run would change them, so time-varying
    attacks are refused.
    """
    if len(sc.phase_starts) > 1:
        raise ConfigError(
            "attacks",
            "[features] / [structural] with factors that change mid-run (time-varying attacks) cannot "
            "run in the distributed runtime: the feature basis is built from the first phase's factors")
    return team_problem(sc)
