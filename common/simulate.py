"""In-process runs: every agent in one process, the references for the distributed runs.

:func:`simulate` is ``deepteams solve``: the structure's own simulator (vectorized where the law
is linear). :func:`simulate_informed` is the in-process twin of ``--mode predicted`` and
``--mode consensus``: every agent runs its own law on its OWN estimate of the aggregate, exactly as
its process does, for every kind of team structure.
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from deepteams.common.control.qp import QPSettings
from deepteams.common.model.parse import check_memory
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.results import Result
from deepteams.common.structures import structure_of
from deepteams.common.structures.base import METHODS, public_of

__all__ = ["METHODS", "Result", "simulate", "simulate_informed", "public_of", "Estimator", "check_size"]


class Estimator(Protocol):
    """How each agent learns the aggregate when no cloud broadcasts it (Section 3C)."""

    def estimate(self, k: int, contributions: np.ndarray) -> np.ndarray:
        """Per-agent estimates (n, p) of the average of the contributions (n, p)."""
        ...


def check_size(sc: Scenario) -> None:
    """ConfigError (exit 2) when the trajectories of all agents cannot fit in memory."""
    per_step = 8.0 * sc.n * (3 * sc.d_x + 2 * sc.d_u)  # x, u, the noise, and a copy of each
    field = "team.T" if sc.n < sc.T else "team.n"
    check_memory(per_step * sc.T, field, f"the trajectories of {sc.n} agents over T = {sc.T} steps")


def simulate(sc: Scenario, method: str = "decomposed", settings: QPSettings = QPSettings()) -> Result:
    """Run the scenario with all agents in this process (``deepteams solve``)."""
    check_size(sc)
    return structure_of(sc).simulate(method, settings)


def simulate_informed(sc: Scenario, info: str | Estimator, method: str = "decomposed",
                      settings: QPSettings = QPSettings()) -> Result:
    """All agents in one process, each acting on its own estimate of the aggregate X (m, d_x).

    ``info``: ``"predicted"`` (no communication after registration: every agent propagates
    X_{k+1} = its law's prediction from the registered X_1), or an :class:`Estimator` such as K
    rounds of consensus (deepteams.consensus.protocol) on the contributions c_i x_i'.
    ``extra["deep_error"]`` is max_i |Xhat_i - X| per step, shape (T,).
    """
    t0 = time.perf_counter()
    check_size(sc)
    st = structure_of(sc)
    predicted = isinstance(info, str)
    st.check_runtime("predicted" if predicted else "consensus", method)
    n, T, m, d = sc.n, sc.T, st.m, sc.d_x
    plants = [st.plant(st.member(i)) for i in range(n)]
    x = np.empty((T, n, d))
    u = np.zeros((T, n, sc.d_u))
    err = np.zeros(T)
    estimator = None if isinstance(info, str) else info
    max_slack = 0.0
    starts = sc.phase_starts
    for k in range(T):
        if k in starts:
            phase = sc.phase_index(k)
            members = st.members(phase)
            public = st.public_of_members(members)
            templates = st.templates(method) if phase == 0 else {}
            laws = [st.law(public, mb, method=method, templates=templates, settings=settings)
                    for mb in members]
        x[k] = [p.x for p in plants]
        contrib = np.stack([st.contribution(mb, p.x) for mb, p in zip(members, plants, strict=True)])
        X = st.aggregate(contrib)
        if estimator is not None:
            Xhat = estimator.estimate(k, contrib.reshape(n, m * d)).reshape(n, m, d)
        elif k == 0:  # predicted: every agent starts from the registered aggregate
            Xhat = np.tile(X, (n, 1, 1))
        err[k] = float(np.max(np.linalg.norm((Xhat - X[None]).reshape(n, -1), axis=1)))
        for i, law in enumerate(laws):
            u[k, i] = law.act(k, plants[i].x, Xhat[i])
            max_slack = max(max_slack, law.last_slack)
        if k < T - 1:
            if estimator is None:
                Xhat = np.stack([law.predict(k, Xhat[i]) for i, law in enumerate(laws)])
            for i, p in enumerate(plants):
                p.advance(k, u[k, i])
    return Result(method=method, x=x, u=u, xbar=st.deep_series(x), cost=st.cost(x, u),
                  max_violation=st.violation(x, u), wall_s=time.perf_counter() - t0,
                  max_slack=max_slack,
                  extra={"deep_error": err, "info": "predicted" if predicted else "consensus"})
