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
the decomposition is the team optimum (S = 1 is common/gauge.py's exact gauge). A sub-population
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
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from deepteams.common.errors import ConfigError, DimensionError, ProtocolError
from deepteams.common.noise import team_noise
from deepteams.common.parse import require_psd
from deepteams.common.qp import QPSettings
from deepteams.common.results import Result
from deepteams.common.rhc import HorizonTemplate, RecedingHorizon
from deepteams.common.riccati import correction_operator, corrections, riccati
from deepteams.common.scenario import Scenario

__all__ = [
    "Population", "PopulationModel", "PopulationBoxes", "parse_populations", "global_weights",
    "PopulationLQ", "PopulationRHC", "JointPopulationLQ", "population_boxes", "population_cost",
    "population_violation", "simulate_populations", "PopulationPublic", "population_public",
    "population_deep", "public_boxes", "PopulationGlobal", "PopulationAgentController", "runtime_model",
    "with_population_factors",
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
    return _global_terms(sc, model.pops, population_public(model, model.alpha, model.gamma, sc.r))


def _global_terms(sc: Scenario, pops: tuple[Population, ...], public: PopulationPublic):
    act = public.active
    ones = np.ones((act.size, act.size))
    Qg = scipy.linalg.block_diag(*[pops[s].Q / public.mu[s] for s in act]) + np.kron(ones, sc.Qbar)
    Rg = scipy.linalg.block_diag(*[pops[s].R / public.mu[s] for s in act]) + np.kron(ones, sc.Rbar)
    q_local = np.concatenate([pops[s].Q @ public.rbar[s] / public.mu[s] for s in act])
    qg = q_local[None, :] + np.tile(sc.qbar, (1, act.size))
    Ag = scipy.linalg.block_diag(*[pops[s].A for s in act])
    Bg = scipy.linalg.block_diag(*[pops[s].B for s in act])
    return 0.5 * (Qg + Qg.T), 0.5 * (Rg + Rg.T), qg, Ag, Bg


# ----------------------------------------------------------------------------- controllers


@dataclass(frozen=True)
class PopulationBoxes:
    """RHC boxes: one local box (every agent) and the stacked global boxes of the active xbar_s."""

    local_x: tuple[np.ndarray, np.ndarray]
    local_u: tuple[np.ndarray, np.ndarray]
    global_x: tuple[np.ndarray, np.ndarray]  # (S' d_x,)
    global_u: tuple[np.ndarray, np.ndarray]  # (S' d_u,)


def _mul(k: np.ndarray | float, v: np.ndarray) -> np.ndarray:
    """k * v with 0 * inf = 0 (interval arithmetic)."""
    with np.errstate(invalid="ignore"):
        out = np.multiply(k, v)
    return np.where(np.asarray(k) == 0, 0.0, out)


def _interval(k: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = _mul(k, lo), _mul(k, hi)
    return np.minimum(a, b), np.maximum(a, b)


def population_boxes(sc: Scenario, model: PopulationModel) -> PopulationBoxes:
    """The generalization of Theorems 2/3 (module docstring), checked by interval arithmetic."""
    return public_boxes(sc, population_public(model, model.alpha, model.gamma, sc.r))


def public_boxes(sc: Scenario, public: PopulationPublic) -> PopulationBoxes:
    """:func:`population_boxes` from the public parameters only (what each agent computes).

    The interval check covers every agent: in N_s, kappa_i [lo_s, hi_s] is extreme at
    kappa_min_s or kappa_max_s; the deep state's local part (1/n) sum_i alpha_i [l, h] (l <= 0 <= h)
    is [l a+ + h a-, h a+ + l a-] with a+- the factor sums.
    """
    c = sc.constraints
    if c is None:
        raise ConfigError("constraints", "the receding-horizon version needs a [constraints] table")
    if sc.rhc.bounds == "announced":
        # docs/split.md: the own box of an agent needs the deep box divided among the
        # populations' deep states, which this construction does not do yet.
        raise ConfigError(
            "rhc.bounds",
            "announced is not implemented for [[populations]]: the agents' own boxes would need "
            "the deep box shared out among the sub-population deep states; use theorem2 or theorem3",
        )
    lam = sc.rhc.lam
    act = public.active
    pi = np.array([1.0 / public.kappa_abs[s] for s in act])
    scale = lam * public.alpha_abs + (1.0 - lam) * pi.sum()
    symmetric = sc.rhc.bounds == "theorem3"
    if not symmetric and public.alpha_neg < 0:
        raise ConfigError("rhc.bounds", "theorem2 needs alpha_i >= 0 in every population; use theorem3")
    out = {}
    for var, lo, hi, lo_bar, hi_bar in (("x", c.x_min, c.x_max, c.xbar_min, c.xbar_max),
                                        ("u", c.u_min, c.u_max, c.ubar_min, c.ubar_max)):
        b_lo, b_hi = np.maximum(lo, lo_bar / scale), np.minimum(hi, hi_bar / scale)
        if symmetric:
            m = np.minimum(b_hi, -b_lo)
            b_lo, b_hi = -m, m
        if (b_lo > 0).any() or (b_hi < 0).any():
            raise ConfigError("constraints", f"the {var} and {var}bar boxes must contain the origin")
        local = (_mul(lam, b_lo), _mul(lam, b_hi))
        glob = (np.concatenate([_mul((1 - lam) * p, b_lo) for p in pi]),
                np.concatenate([_mul((1 - lam) * p, b_hi) for p in pi]))
        # Interval check: every agent, and the deep state sum_s [(1/n) sum alpha_i dy_i + ybar_s].
        d = lo.size
        g_lo, g_hi = glob[0].reshape(act.size, d), glob[1].reshape(act.size, d)
        lo1, hi1 = _interval(public.kappa_min[act][:, None], g_lo, g_hi)
        lo2, hi2 = _interval(public.kappa_max[act][:, None], g_lo, g_hi)
        k_lo, k_hi = np.minimum(lo1, lo2), np.maximum(hi1, hi2)
        a_lo = _mul(public.alpha_pos, local[0]) + _mul(public.alpha_neg, local[1])
        a_hi = _mul(public.alpha_pos, local[1]) + _mul(public.alpha_neg, local[0])
        dev = [
            (local[0][None] + k_lo, lo[None], False, f"{var}_min"),
            (local[1][None] + k_hi, hi[None], True, f"{var}_max"),
            ((a_lo + g_lo.sum(0))[None], lo_bar[None], False, f"{var}bar_min"),
            ((a_hi + g_hi.sum(0))[None], hi_bar[None], True, f"{var}bar_max"),
        ]
        for found, limit, upper, key in dev:
            tol = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(limit), limit, 0.0)))
            with np.errstate(invalid="ignore"):
                bad = found > limit + tol if upper else found < limit - tol
            if bad.any():
                raise ConfigError("rhc.bounds", f"the population boxes do not guarantee constraints.{key}")
        out[var] = (local, glob)
    return PopulationBoxes(local_x=out["x"][0], local_u=out["u"][0], global_x=out["x"][1],
                           global_u=out["u"][1])


class PopulationGlobal:
    """The global problem over the stacked active deep states X (S' d_x,): LQ, or RHC with boxes.

    Built from the public parameters only. ``act(k, X) -> vbar`` (S' d_u,).
    """

    def __init__(self, sc: Scenario, pops: tuple[Population, ...], public: PopulationPublic,
                 boxes: PopulationBoxes | None, settings: QPSettings = QPSettings()) -> None:
        self.Qg, self.Rg, self.qg, self.Ag, self.Bg = _global_terms(sc, pops, public)
        self.T = sc.T
        self.rhc: RecedingHorizon | None = None
        if boxes is None:
            self.gains = riccati(self.Ag, self.Bg, self.Qg, self.Rg, sc.T)
            self.g = corrections(self.gains, self.qg)
        else:
            self.rhc = RecedingHorizon(self.Ag, self.Bg, self.Qg, self.Rg, T=sc.T, H=sc.rhc.H,
                                       v_box=boxes.global_u, y_box=boxes.global_x,
                                       penalty=sc.rhc.penalty, settings=settings,
                                       what="global RHC of the populations")

    @property
    def last_slack(self) -> float:
        return self.rhc.last_slack if self.rhc is not None else 0.0

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros(self.Bg.shape[1])
        if self.rhc is not None:
            return self.rhc.act(k, X, self.qg)
        return self.gains.theta[k] @ X + self.gains.L[k] @ self.g[k + 1]


def _local_lq(p: Population, T: int) -> tuple[np.ndarray, np.ndarray]:
    """(theta_k, M_k = L_k G_{k+1}) of the local LQ of population p: dv = theta dx + M dr."""
    gains = riccati(p.A, p.B, p.Q, p.R, T)
    G = correction_operator(gains, p.Q)
    d_x, d_u = p.B.shape
    M = np.einsum("kux,kxy->kuy", gains.L, G[1:]) if T > 1 else np.zeros((0, d_u, d_x))
    return gains.theta, M


class _Split:
    """What the decomposed controllers share: the gauge and the reference split."""

    def __init__(self, sc: Scenario, model: PopulationModel) -> None:
        self.sc, self.model = sc, model
        self.public = population_public(model, model.alpha, model.gamma, sc.r)
        self.rbar = self.public.rbar  # (S, d_x)
        self.dr = sc.r - model.kappa[:, None] * self.rbar[model.of]

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stacked active deep states (S' d_x,), deviations dx (n, d_x))."""
        m = self.model
        xs = m.deep(x)
        return xs[m.active].reshape(-1), x - m.kappa[:, None] * xs[m.of]

    def combine(self, dv: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        """u_i = dv_i + kappa_i vbar_{s(i)}."""
        m = self.model
        full = np.zeros((m.S, self.sc.d_u))
        full[m.active] = vbar.reshape(m.active.size, -1)
        return dv + m.kappa[:, None] * full[m.of]


class PopulationLQ(_Split):
    """Decomposed optimal law (unconstrained): S local Riccati equations and one global one."""

    def __init__(self, sc: Scenario, model: PopulationModel) -> None:
        super().__init__(sc, model)
        self.glob = PopulationGlobal(sc, model.pops, self.public, None)
        self.local = [_local_lq(p, sc.T) for p in model.pops]

    def act(self, k: int, x: np.ndarray) -> np.ndarray:
        sc, m = self.sc, self.model
        if k >= sc.T - 1:
            return np.zeros((sc.n, sc.d_u))
        X, dx = self.split(x)
        vbar = self.glob.act(k, X)
        dv = np.empty((sc.n, sc.d_u))
        for p, (theta, M) in zip(m.pops, self.local, strict=True):
            i = p.members
            dv[i] = dx[i] @ theta[k].T + self.dr[i] @ M[k].T
        return self.combine(dv, vbar)


class PopulationRHC(_Split):
    """Decomposed RHC: one local QP per agent (templates shared in a population), one global QP."""

    def __init__(self, sc: Scenario, model: PopulationModel, settings: QPSettings = QPSettings()) -> None:
        super().__init__(sc, model)
        self.boxes = public_boxes(sc, self.public)
        bx = self.boxes
        self.glob = PopulationGlobal(sc, model.pops, self.public, bx, settings)
        self.local: list[RecedingHorizon] = [None] * sc.n  # type: ignore[list-item]
        self.q_local = np.empty((sc.n, sc.d_x))
        for p in model.pops:
            templates: dict[int, HorizonTemplate] = {}
            for i in p.members:
                self.local[i] = RecedingHorizon(
                    p.A, p.B, p.Q, p.R, T=sc.T, H=sc.rhc.H, v_box=bx.local_u, y_box=bx.local_x,
                    penalty=sc.rhc.penalty, settings=settings, templates=templates,
                    what=f"local RHC of agent {i} ({p.name})")
                self.q_local[i] = p.Q @ self.dr[i]
        self.last_slack = 0.0

    def act(self, k: int, x: np.ndarray) -> np.ndarray:
        sc = self.sc
        if k >= sc.T - 1:
            self.last_slack = 0.0
            return np.zeros((sc.n, sc.d_u))
        X, dx = self.split(x)
        vbar = self.glob.act(k, X)
        dv = np.stack([loc.act(k, dx[i], np.broadcast_to(self.q_local[i], (sc.T, sc.d_x)))
                       for i, loc in enumerate(self.local)])
        self.last_slack = max([self.glob.last_slack] + [loc.last_slack for loc in self.local])
        return self.combine(dv, vbar)


class PopulationAgentController:
    """Agent i's share of :class:`PopulationLQ` / :class:`PopulationRHC`: ``act(k, x_i, X) -> u_i``.

    From its private (alpha_i, gamma_i, r_i), the public parameters and the S sub-population
    deep states X (S, d_x) only; of ``model`` it reads the partition and the matrices
    (A_s, B_s, Q_s, R_s), which are in the scenario file. Same arithmetic as the vectorized
    controllers, row by row.
    """

    def __init__(self, sc: Scenario, model: PopulationModel, public: PopulationPublic, agent: int,
                 alpha: float, gamma: float, r: np.ndarray,
                 templates: dict[int, HorizonTemplate] | None = None,
                 settings: QPSettings = QPSettings()) -> None:
        if public.S != model.S:
            raise DimensionError("populations", (model.S,), (public.S,))
        self.T, self.d_u = sc.T, sc.d_u
        self.s = s = int(model.of[agent])
        p = model.pops[s]
        self.kappa = public.kappa(s, alpha, gamma)
        self.dr = np.asarray(r, dtype=float) - self.kappa * public.rbar[s]
        self.active = public.active
        slot = np.flatnonzero(self.active == s)
        self.slot = int(slot[0]) if slot.size else -1  # block of vbar_s in the global action
        boxes = public_boxes(sc, public) if sc.constraints is not None else None
        self.glob = PopulationGlobal(sc, model.pops, public, boxes, settings)
        self.rhc: RecedingHorizon | None = None
        if boxes is None:
            self.theta, self.M = _local_lq(p, sc.T)
        else:
            self.rhc = RecedingHorizon(
                p.A, p.B, p.Q, p.R, T=sc.T, H=sc.rhc.H, v_box=boxes.local_u, y_box=boxes.local_x,
                penalty=sc.rhc.penalty, settings=settings,
                templates=templates if templates is not None else {},
                what=f"local RHC of agent {agent} ({p.name})")
            self.q_local = np.broadcast_to(p.Q @ self.dr, (sc.T, sc.d_x))
        self.last_slack = 0.0
        self.last_global = np.zeros(sc.d_u)
        self.last_vbar = np.zeros(self.active.size * sc.d_u)  # every population's global action

    def act(self, k: int, x: np.ndarray, X: np.ndarray) -> np.ndarray:
        """u_i at step k from the own state x (d_x,) and the deep states X (S, d_x)."""
        if k >= self.T - 1:
            self.last_slack = 0.0
            return np.zeros(self.d_u)
        vbar = self.glob.act(k, X[self.active].reshape(-1))
        self.last_vbar = vbar
        dx = x - self.kappa * X[self.s]
        if self.rhc is None:
            dv = (dx[None, :] @ self.theta[k].T + self.dr[None, :] @ self.M[k].T)[0]
        else:
            dv = self.rhc.act(k, dx, self.q_local)
            self.last_slack = max(self.glob.last_slack, self.rhc.last_slack)
        mine = vbar.reshape(self.active.size, -1)[self.slot] if self.slot >= 0 else np.zeros(self.d_u)
        self.last_global = mine
        return dv + self.kappa * mine


class JointPopulationLQ:
    """The oracle: one Riccati recursion over the joint state (n d_x), no gauge."""

    def __init__(self, sc: Scenario, model: PopulationModel) -> None:
        n = sc.n
        C = model.alpha[None, :] / n
        pops = [model.pops[s] for s in model.of]
        A = scipy.linalg.block_diag(*[p.A for p in pops])
        B = scipy.linalg.block_diag(*[p.B for p in pops])
        w = model.gamma / n
        CC = C.T @ C
        Qj = scipy.linalg.block_diag(*[wi * p.Q for wi, p in zip(w, pops, strict=True)])
        Rj = scipy.linalg.block_diag(*[wi * p.R for wi, p in zip(w, pops, strict=True)])
        Qj, Rj = Qj + np.kron(CC, sc.Qbar), Rj + np.kron(CC, sc.Rbar)
        local = np.concatenate([wi * p.Q @ ri for wi, p, ri in zip(w, pops, sc.r, strict=True)])
        q = local[None, :] + np.kron(C, sc.qbar).reshape(sc.T, -1)
        self.gains = riccati(A, B, 0.5 * (Qj + Qj.T), 0.5 * (Rj + Rj.T), sc.T)
        self.g = corrections(self.gains, q)
        self.T, self.n, self.d_u = sc.T, n, sc.d_u

    def act(self, k: int, x: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros((self.n, self.d_u))
        return (self.gains.theta[k] @ x.reshape(-1) + self.gains.L[k] @ self.g[k + 1]).reshape(self.n, -1)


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


def simulate_populations(sc: Scenario, method: str = "decomposed",
                         settings: QPSettings = QPSettings()) -> Result:
    """Run a scenario with ``[[populations]]``: decomposed (LQ or RHC) or centralized (joint LQ)."""
    if method not in METHODS:
        raise ConfigError("method", f"expected {' or '.join(METHODS)} with populations, found {method!r}")
    t0 = time.perf_counter()
    model = parse_populations(sc)
    n, T = sc.n, sc.T
    if method == "centralized":
        if sc.constraints is not None:
            raise ConfigError("method", "the centralized oracle of [[populations]] is for Problem 1 only")
        ctrl: Any = JointPopulationLQ(sc, model)
    else:
        ctrl = PopulationLQ(sc, model) if sc.constraints is None else PopulationRHC(sc, model, settings)
    x = np.empty((T, n, sc.d_x))
    u = np.zeros((T, n, sc.d_u))
    w = team_noise(sc.seed, n, T, sc.d_x, sc.noise_std)
    x[0] = sc.x0
    max_slack = 0.0
    for k in range(T):
        u[k] = ctrl.act(k, x[k])
        max_slack = max(max_slack, getattr(ctrl, "last_slack", 0.0))
        if k < T - 1:
            for p in model.pops:
                i = p.members
                x[k + 1, i] = x[k, i] @ p.A.T + u[k, i] @ p.B.T + w[k, i]
    xbar = np.einsum("i,tid->td", model.alpha, x) / n
    return Result(
        method=method, x=x, u=u, xbar=xbar, cost=population_cost(sc, model, x, u),
        max_violation=population_violation(sc, model, x, u), wall_s=time.perf_counter() - t0,
        max_slack=max_slack,
        extra={"populations": model.S, "global_size": int(model.active.size * sc.d_x)},
    )
