"""Multiple sub-populations (Section 4A): S local Riccati equations and one global one of size S d_x.

Agent i belongs to sub-population s(i) with its own (A_s, B_s, Q_s, R_s); every agent keeps its
own (alpha_i, gamma_i, r_i). The deep state is still xbar = (1/n) sum_i alpha_i x_i, and it is
the sum of the sub-population deep states xbar_s := (1/n) sum_{i in N_s} alpha_i x_i.

Derivation (exact gauge per sub-population). Let mu_s := (1/n) sum_{i in N_s} alpha_i^2 / gamma_i
and kappa_i := alpha_i / (gamma_i mu_s) for i in N_s, and write x_i = dx_i + kappa_i xbar_s
(likewise u_i, r_i with rbar_s). Then (1/n) sum_{N_s} alpha_i dx_i = 0 and
(1/n) sum_{N_s} gamma_i kappa_i^2 = 1/mu_s, so the cross terms of eq. (per_step_cost) vanish
and, per sub-population,

    (1/n) sum_{N_s} gamma_i |x_i - r_i|_{Q_s} = (1/n) sum_{N_s} gamma_i |dx_i - dr_i|_{Q_s}
                                                + (1/mu_s) |xbar_s - rbar_s|_{Q_s}.

Because A_s, B_s are shared inside N_s, dx_i and xbar_s follow A_s, B_s (eqs. global_dynamics,
local_dynamics). The team cost is the sum of n local LQ problems (one Riccati per sub-population,
shared by its agents) and one global LQ problem over the stacked state X = (xbar_1, ..., xbar_S),
of size S d_x, with block-diagonal dynamics diag(A_s), diag(B_s) and weights

    Q_G = diag(Q_s / mu_s) + (1 1') (x) Qbar,   R_G = diag(R_s / mu_s) + (1 1') (x) Rbar,
    q_G,t = (Q_s rbar_s / mu_s + Qbar s_t)_s   (cost |X|_{Q_G} - 2 q_G' X).

The global cost couples the xbar_s only through xbar = sum_s xbar_s. The local laws are linear in
(dx_i, dr_i) with operators shared inside N_s, so they keep (1/n) sum_{N_s} alpha_i dx_i = 0:
the decomposition is the team optimum (S = 1 is common/control/gauge.py's exact gauge). A sub-population
whose factors are all zero has no deep state: its agents solve only their local problem.

Receding horizon (Problems 3-4 with S sub-populations): u_i = dv_i + kappa_i vbar_s, with one
local box lambda B for every dv_i and the box (1 - lambda) pi_s B for vbar_s, pi_s = 1 / max_{N_s}
|kappa_i|. Then kappa_i pi_s <= 1 keeps every agent in B, and the deep state
sum_s [(1/n) sum_{N_s} alpha_i dy_i + ybar_s] lies in c B with c = lambda (1/n) sum |alpha_i| +
(1 - lambda) sum_s pi_s; B is the largest box (symmetric for theorem3) inside [a, b] and
[abar, bbar] / c. :func:`population_boxes` checks the result by interval arithmetic.

Distributed runtime (``deepteams run --mode broadcast``): agent i registers (alpha_i, gamma_i,
r_i, s(i)); the cloud server computes :func:`population_public` (mu_s, rbar_s, the range of
kappa_i in N_s, and the factor sums the boxes need) and, every step, the S deep states
:func:`population_deep` from the contributions alpha_i x_i. :class:`PopulationAgentController`
is agent i's share of :class:`PopulationLQ` / :class:`PopulationRHC`, from its private data and
those public numbers only: looping it over the agents gives simulate_populations.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from deepteams.common.errors import ConfigError, DimensionError, ProtocolError
from deepteams.common.model.parse import require_psd
from deepteams.common.model.scenario import Scenario

__all__ = [
    "Population", "PopulationModel", "parse_populations", "global_weights", "population_cost",
    "population_violation", "PopulationPublic", "population_public", "population_deep", "runtime_model",
    "with_population_factors", "METHODS", "global_terms",
]

METHODS = ("decomposed", "centralized")


@dataclass(frozen=True)
class Population:
    """One sub-population: its agents (ids, shape (m,)) and its own model matrices."""

    name: str
    members: np.ndarray
    A: np.ndarray  # (d_x, d_x)
    B: np.ndarray  # (d_x, d_u)
    Q: np.ndarray  # (d_x, d_x)
    R: np.ndarray  # (d_u, d_u)


@dataclass(frozen=True)
class PopulationModel:
    """The partition and the factors in force. ``of`` (n,) maps agents to populations."""

    pops: tuple[Population, ...]
    of: np.ndarray  # (n,) int
    alpha: np.ndarray  # (n,)
    gamma: np.ndarray  # (n,)
    mu: np.ndarray  # (S,) mu_s = (1/n) sum_{N_s} alpha_i^2 / gamma_i
    kappa: np.ndarray  # (n,) alpha_i / (gamma_i mu_s), 0 where mu_s = 0

    @property
    def S(self) -> int:
        return len(self.pops)

    @property
    def active(self) -> np.ndarray:
        """Indices of the sub-populations with a deep state (mu_s > 0): the global blocks."""
        return np.flatnonzero(self.mu > 0)

    def deep(self, values: np.ndarray) -> np.ndarray:
        """Sub-population deep states (1/n) sum_{N_s} alpha_i v_i: (n, d) -> (S, d)."""
        return population_deep(self.of, self.S, self.alpha[:, None] * values)


def population_deep(of: np.ndarray, S: int, contrib: np.ndarray) -> np.ndarray:
    """xbar_s = (1/n) sum_{i in N_s} contrib_i, summed in agent order: (n, d) -> (S, d).

    ``contrib`` holds the contributions alpha_i v_i. The cloud server and the in-process
    controllers both call this, so the two runs see the same bits.
    """
    out = np.zeros((S, contrib.shape[1]))
    np.add.at(out, of, contrib)
    return out / contrib.shape[0]


def _mu_kappa(of: np.ndarray, S: int, alpha: np.ndarray, gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mu_s (S,) and kappa_i (n,) of the exact gauge per sub-population (0 where mu_s = 0)."""
    mu = np.zeros(S)
    np.add.at(mu, of, alpha**2 / gamma)
    mu /= alpha.size
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(mu[of] > 0, alpha / (gamma * mu[of]), 0.0)
    return mu, kappa


# ----------------------------------------------------------------------------- parsing


def _factors(value: float | tuple[float, ...] | str, where: str, m: int,
             alpha: np.ndarray | None) -> np.ndarray:
    """Per-member factors of a population table (one value, one per member, or "alpha")."""
    if isinstance(value, str):
        if alpha is None:
            raise ConfigError(where, 'expected a number or a list of one number per member')
        return alpha.copy()
    v = np.full(m, float(value)) if isinstance(value, float | int) else np.array(value, dtype=float)
    if v.shape != (m,):
        raise DimensionError(where, (m,), v.shape)
    return v


def parse_populations(sc: Scenario) -> PopulationModel:
    """Validate ``[[populations]]`` of the scenario (fields named ``populations[k].key``).

    Each table: ``name``, ``agents`` (a list of ids, or a count taken from the lowest free ids;
    at most one table may omit it and takes every agent left), ``A``, ``B``, ``Q``, ``R``
    (default: the scenario's), and optionally ``alpha`` and ``gamma`` (a number or one per member;
    ``gamma = "alpha"``), which replace the ``[agents]`` values of the members.
    """
    tables = sc.tables.populations
    if not tables:
        raise ConfigError("populations", "expected a non-empty array of tables [[populations]]")
    if sc.local_reference == "deep_state":
        raise ConfigError(
            "cost.local_reference",
            '"deep_state" is not supported with [[populations]] (|x_i - xbar|_{Q_s} couples the '
            "sub-population deep states through each Q_s); write the cost in the standard form",
        )
    n = sc.n
    owner = np.full(n, -1)
    # Explicit id lists first, then counts, then the one table that takes the rest.
    members: list[np.ndarray | None] = [None] * len(tables)
    for k, tab in enumerate(tables):
        ids = tab.agents
        if isinstance(ids, tuple):
            taken = [i for i in ids if owner[i] >= 0 or ids.count(i) > 1]
            if taken:
                raise ConfigError(f"populations[{k}].agents", f"agent {taken[0]} is in two populations")
            owner[list(ids)] = k
            members[k] = np.array(sorted(ids))
    for k, tab in enumerate(tables):
        count = tab.agents
        if not isinstance(count, int):
            continue
        free = np.flatnonzero(owner < 0)
        if free.size < count:
            raise ConfigError(f"populations[{k}].agents", f"asks for {count} agents, {free.size} are left")
        owner[free[:count]] = k
        members[k] = free[:count]
    rest = [k for k, tab in enumerate(tables) if tab.agents is None]
    if len(rest) > 1:
        raise ConfigError(f"populations[{rest[1]}].agents", "only one population may omit agents")
    free = np.flatnonzero(owner < 0)
    if rest:
        if free.size == 0:
            raise ConfigError(f"populations[{rest[0]}].agents", "no agent is left for this population")
        owner[free] = rest[0]
        members[rest[0]] = free
    elif free.size:
        raise ConfigError("populations", f"agent {int(free[0])} belongs to no population (team.n = {n})")

    alpha, gamma = sc.alpha.copy(), sc.gamma.copy()
    pops = []
    for k, tab in enumerate(tables):
        where = f"populations[{k}]"
        idx = members[k]
        assert idx is not None
        name = tab.name
        A = sc.A if tab.A is None else tab.A
        B = sc.B if tab.B is None else tab.B
        Q = sc.Q if tab.Q is None else tab.Q
        R = sc.R if tab.R is None else tab.R
        if tab.alpha is not None:
            if sc.attacks:
                raise ConfigError(f"{where}.alpha", "cannot be combined with [[attacks]] (they set alpha)")
            alpha[idx] = _factors(tab.alpha, f"{where}.alpha", idx.size, None)
        if tab.gamma is not None:
            gamma[idx] = _factors(tab.gamma, f"{where}.gamma", idx.size, alpha[idx])
        if (gamma[idx] <= 0).any():
            raise ConfigError(f"{where}.gamma", "every gamma_i must be > 0")
        pops.append(Population(name=name, members=idx, A=A, B=B, Q=Q, R=R))
    of = owner.astype(int)
    mu, kappa = _mu_kappa(of, len(pops), alpha, gamma)
    if not (mu > 0).any():
        raise ConfigError("agents.alpha", "all influence factors are zero: there is no deep state")
    model = PopulationModel(pops=tuple(pops), of=of, alpha=alpha, gamma=gamma, mu=mu, kappa=kappa)
    Qg, Rg, _, _, _ = global_weights(sc, model)
    _check_global(Qg, Rg, model)
    return model


def _check_global(Qg: np.ndarray, Rg: np.ndarray, model: PopulationModel) -> None:
    mus = ", ".join(f"{m:.4g}" for m in model.mu[model.active])
    for M, field_name, definite in ((Qg, "cost.Qbar", False), (Rg, "cost.Rbar", True)):
        require_psd(M, field_name, definite=definite,
                    what=f" as the global weight diag(W_s / mu_s) + 11' (x) {field_name[5:]} of the "
                         f"sub-populations (mu_s = {mus})")


def runtime_model(sc: Scenario) -> PopulationModel:
    """:func:`parse_populations` for the distributed runtime, which needs factors constant in time.

    simulate_populations keeps the factors of the first phase for the whole run; agents that
    re-register when a time-varying attack starts would not, so such scenarios are refused.
    """
    if len(sc.phase_starts) > 1:
        raise ConfigError(
            "attacks",
            "[[populations]] with factors that change mid-run (time-varying attacks) cannot run in "
            "the distributed runtime: simulate_populations keeps the first phase's factors",
        )
    return parse_populations(sc)


def with_population_factors(sc: Scenario) -> Scenario:
    """The scenario with the factors of ``[[populations]]`` in force as its alpha and gamma.

    What the runtime's summary needs to compute xbar = (1/n) sum_i alpha_i x_i from the agents'
    files. :func:`parse_populations` gives the same model for the result as for ``sc``.
    """
    model = runtime_model(sc)
    phases = tuple(dataclasses.replace(ph, alpha=model.alpha.copy(), gamma=model.gamma.copy())
                   for ph in sc.phases)
    return sc.replace(alpha=model.alpha.copy(), gamma=model.gamma.copy(), phases=phases)


# ----------------------------------------------------------------------------- public parameters


@dataclass(frozen=True)
class PopulationPublic:
    """The sub-populations' public parameters, computed by the cloud server from the registrations.

    Per population s: mu_s, rbar_s = (1/n) sum_{N_s} alpha_i r_i and the range of
    kappa_i = alpha_i / (gamma_i mu_s) over N_s (0 where mu_s = 0). For the RHC boxes: the factor
    sums (1/n) sum_i |alpha_i|, (1/n) sum_i max(alpha_i, 0) and (1/n) sum_i min(alpha_i, 0).
    """

    n: int
    mu: np.ndarray  # (S,)
    rbar: np.ndarray  # (S, d_x)
    kappa_min: np.ndarray  # (S,)
    kappa_max: np.ndarray  # (S,)
    alpha_abs: float
    alpha_pos: float
    alpha_neg: float

    @property
    def S(self) -> int:
        return int(self.mu.size)

    @property
    def active(self) -> np.ndarray:
        """Indices of the sub-populations with a deep state (mu_s > 0)."""
        return np.flatnonzero(self.mu > 0)

    @property
    def kappa_abs(self) -> np.ndarray:
        """max_{N_s} |kappa_i|, shape (S,)."""
        return np.maximum(np.abs(self.kappa_min), np.abs(self.kappa_max))

    def kappa(self, s: int, alpha: float, gamma: float) -> float:
        """kappa_i of an agent of population s (the same arithmetic as the vectorized gauge)."""
        mu = float(self.mu[s])
        return float(alpha) / (float(gamma) * mu) if mu > 0 else 0.0

    def to_vector(self) -> np.ndarray:
        """[S, then per s: mu_s, kappa_min_s, kappa_max_s, rbar_s (d_x), then the three sums]."""
        rows = np.column_stack([self.mu, self.kappa_min, self.kappa_max, self.rbar])
        return np.concatenate([[float(self.S)], rows.reshape(-1),
                               [self.alpha_abs, self.alpha_pos, self.alpha_neg]])

    @staticmethod
    def from_vector(v: Any, n: int, S: int, d_x: int) -> PopulationPublic:
        """Inverse of :meth:`to_vector`; ProtocolError when it does not fit S populations in R^d_x."""
        v = np.asarray(v, dtype=float).reshape(-1)
        want = 1 + S * (3 + d_x) + 3
        if v.size != want or v[0] != S:
            found = int(v[0]) if v.size and np.isfinite(v[0]) else "?"
            raise ProtocolError(f"population parameters: expected {want} numbers for S = {S} "
                                f"populations of d_x = {d_x}, found {v.size} (S = {found})")
        if not np.isfinite(v).all():
            raise ProtocolError("population parameters: entries must be finite numbers")
        rows = v[1:1 + S * (3 + d_x)].reshape(S, 3 + d_x)
        mu, kmin, kmax = rows[:, 0].copy(), rows[:, 1].copy(), rows[:, 2].copy()
        if (mu < 0).any() or (kmin > kmax).any() or not (mu > 0).any():
            raise ProtocolError("population parameters: need mu_s >= 0 (one > 0) and kappa_min <= kappa_max")
        return PopulationPublic(n=n, mu=mu, rbar=rows[:, 3:].copy(), kappa_min=kmin, kappa_max=kmax,
                                alpha_abs=float(v[-3]), alpha_pos=float(v[-2]), alpha_neg=float(v[-1]))


def population_public(model: PopulationModel, alpha: np.ndarray, gamma: np.ndarray,
                      r: np.ndarray) -> PopulationPublic:
    """The public parameters from the registered (alpha_i, gamma_i, r_i), in agent order.

    ``model`` gives only the partition (model.of, the members); alpha, gamma (n,) and r (n, d_x)
    are what the agents registered. The same arithmetic as :func:`parse_populations`, so the
    server and the in-process controllers agree to the last bit.
    """
    n = model.of.size
    alpha, gamma, r = (np.asarray(a, dtype=float) for a in (alpha, gamma, r))
    for name, a, shape in (("alpha", alpha, (n,)), ("gamma", gamma, (n,)), ("r", r, (n, r.shape[-1]))):
        if a.shape != shape:
            raise DimensionError(name, shape, a.shape)
    mu, kappa = _mu_kappa(model.of, model.S, alpha, gamma)
    return PopulationPublic(
        n=n, mu=mu, rbar=population_deep(model.of, model.S, alpha[:, None] * r),
        kappa_min=np.array([kappa[p.members].min() for p in model.pops]),
        kappa_max=np.array([kappa[p.members].max() for p in model.pops]),
        alpha_abs=float(np.abs(alpha).mean()), alpha_pos=float(np.maximum(alpha, 0.0).sum() / n),
        alpha_neg=float(np.minimum(alpha, 0.0).sum() / n),
    )


def global_weights(sc: Scenario, model: PopulationModel):
    """(Q_G, R_G, q_G (T, S' d_x), A_G, B_G) of the global problem over the active xbar_s."""
    return global_terms(sc, model.pops, population_public(model, model.alpha, model.gamma, sc.r))


def global_terms(sc: Scenario, pops: tuple[Population, ...], public: PopulationPublic):
    act = public.active
    ones = np.ones((act.size, act.size))
    Qg = scipy.linalg.block_diag(*[pops[s].Q / public.mu[s] for s in act]) + np.kron(ones, sc.Qbar)
    Rg = scipy.linalg.block_diag(*[pops[s].R / public.mu[s] for s in act]) + np.kron(ones, sc.Rbar)
    q_local = np.concatenate([pops[s].Q @ public.rbar[s] / public.mu[s] for s in act])
    qg = q_local[None, :] + np.tile(sc.qbar, (1, act.size))
    Ag = scipy.linalg.block_diag(*[pops[s].A for s in act])
    Bg = scipy.linalg.block_diag(*[pops[s].B for s in act])
    return 0.5 * (Qg + Qg.T), 0.5 * (Rg + Rg.T), qg, Ag, Bg


# ----------------------------------------------------------------------------- evaluation


def _quad(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    return np.einsum("...i,ij,...j->...", v, M, v)


def population_cost(sc: Scenario, model: PopulationModel, x: np.ndarray, u: np.ndarray) -> float:
    """J_n of eq. (total_cost) with each agent's own Q_s(i), R_s(i): x (T, n, d_x), u (T, n, d_u)."""
    n = sc.n
    local = 0.0
    for p in model.pops:
        i = p.members
        g = model.gamma[i][None, :]
        local += float((g * (_quad(x[:, i] - sc.r[i][None], p.Q) + _quad(u[:, i], p.R))).sum()) / n
    xbar = np.einsum("i,tid->td", model.alpha, x) / n
    ubar = np.einsum("i,tid->td", model.alpha, u) / n
    Qbar_in = sc.Qbar if sc.Qbar_input is None else sc.Qbar_input
    glob = _quad(xbar, sc.Qbar) - 2 * np.einsum("ti,ti->t", sc.qbar, xbar) + _quad(sc.s, Qbar_in)
    return local + float((glob + _quad(ubar, sc.Rbar)).sum())


def population_violation(sc: Scenario, model: PopulationModel, x: np.ndarray, u: np.ndarray) -> float:
    """Largest violation of Problem 2's boxes over agents, the deep state and the deep action."""
    c = sc.constraints
    if c is None:
        return 0.0
    xbar = np.einsum("i,tid->td", model.alpha, x) / sc.n
    ubar = np.einsum("i,tid->td", model.alpha, u[:-1]) / sc.n
    parts = [x - c.x_max, c.x_min - x, u[:-1] - c.u_max, c.u_min - u[:-1],
             xbar - c.xbar_max, c.xbar_min - xbar, ubar - c.ubar_max, c.ubar_min - ubar]
    return max(max(float(np.max(p, initial=-np.inf)) for p in parts), 0.0)
