"""The team problem of Section 4B: the terms of its cost, and its evaluation over all n agents.

Each :class:`Term` holds its feature form (common weights and f features, what the
decomposition of common/model/features.py solves) and, built on first use only, its exact joint form
over the stacked states of all n agents (what the true cost, the centralized oracle and the
batch optimum use). See common/model/features.py for the derivation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from deepteams.common.errors import ConfigError
from deepteams.common.model.graphs import laplacian
from deepteams.common.model.noise import team_noise
from deepteams.common.model.scenario import Scenario

__all__ = ["STAGES", "Term", "TeamProblem", "base_term", "feature_set_term", "cohesive_term", "dominant",
           "true_cost", "rollout", "batch_optimum"]

STAGES = ("all", "decisions")  # t = 1..T, or t = 1..T-1 (the stages with a decision u_t)


# ----------------------------------------------------------------------------- terms


_JOINT = ("JQ", "JR", "JN", "jq", "const")


@dataclass(frozen=True)
class Term:
    """One quadratic term of the team cost, in joint form (true) and feature form (for the decomposition).

    Joint form over the stacked x = (x_1..x_n): |x|_{JQ} - 2 jq_t' x + |u|_{JR} + 2 x' JN u + const_t.
    Feature form: gamma-weighted local weights (Q, R, N) and f features F (n, f) with the global
    weights over the stacked (X^1..X^f): Qf (f d_x)^2, Rf (f d_u)^2, Nf (f d_x, f d_u), qf (T, f d_x).

    The joint form is (n d_x)^2 numbers: it is built on first use only (``joint`` returns it as a
    dict of the names in ``_JOINT``), so an agent or the cloud server, which need only the
    feature form and their own row of F, never hold an n-sized matrix.
    """

    name: str
    stages: str
    Q: np.ndarray
    R: np.ndarray
    N: np.ndarray
    F: np.ndarray  # (n, f)
    Qf: np.ndarray
    Rf: np.ndarray
    Nf: np.ndarray
    qf: np.ndarray  # (T, f d_x)
    joint: Callable[[], dict[str, np.ndarray]] = field(repr=False, compare=False, default=dict)
    labels: tuple[str, ...] = ()
    table: str = "features"  # the scenario table it comes from, for error messages
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        # A gain of 1e300 squared in a soft constraint's weights was inf: solve ended in numpy's
        # "array must not contain infs or NaNs" traceback, validate said valid.
        for attr in ("Q", "R", "N", "F", "Qf", "Rf", "Nf", "qf"):
            if not np.isfinite(getattr(self, attr)).all():
                where = self.table if self.table == "cost" else f"{self.table}.{self.name}"
                raise ConfigError(where, f"its cost's {attr} is not finite (a product of its weights, "
                                         "gains and factors overflows): expected smaller values")

    def _joint(self, name: str) -> np.ndarray:
        if not self._cache:
            self._cache.update(self.joint())
        return self._cache[name]

    @property
    def JQ(self) -> np.ndarray:
        return self._joint("JQ")

    @property
    def JR(self) -> np.ndarray:
        return self._joint("JR")

    @property
    def JN(self) -> np.ndarray:
        return self._joint("JN")

    @property
    def jq(self) -> np.ndarray:
        """(T, n d_x)"""
        return self._joint("jq")

    @property
    def const(self) -> np.ndarray:
        """(T,)"""
        return self._joint("const")

    def active(self, T: int) -> np.ndarray:
        """Boolean (T,): the stages at which the term is counted."""
        on = np.ones(T, dtype=bool)
        if self.stages == "decisions":
            on[-1] = False
        return on


def _zeros_term(name: str, stages: str, n: int, T: int, d_x: int, d_u: int, f: int) -> dict[str, Any]:
    return dict(
        name=name, stages=stages,
        Q=np.zeros((d_x, d_x)), R=np.zeros((d_u, d_u)), N=np.zeros((d_x, d_u)), F=np.zeros((n, f)),
        Qf=np.zeros((f * d_x, f * d_x)), Rf=np.zeros((f * d_u, f * d_u)), Nf=np.zeros((f * d_x, f * d_u)),
        qf=np.zeros((T, f * d_x)),
    )


def _joint_zeros(n: int, T: int, d_x: int, d_u: int, **parts: np.ndarray) -> dict[str, np.ndarray]:
    """A joint form: the given parts, zeros for the others."""
    out = dict(JQ=np.zeros((n * d_x, n * d_x)), JR=np.zeros((n * d_u, n * d_u)),
               JN=np.zeros((n * d_x, n * d_u)), jq=np.zeros((T, n * d_x)), const=np.zeros(T))
    out.update(parts)
    return out


def base_term(sc: Scenario) -> Term:
    """The scenario's own cost, eq. (per_step_cost): feature 0 is alpha."""
    n, T, d_x, d_u = sc.n, sc.T, sc.d_x, sc.d_u
    t = _zeros_term("base", "all", n, T, d_x, d_u, 1)
    Qbar_in = sc.Qbar if sc.Qbar_input is None else sc.Qbar_input

    def joint() -> dict[str, np.ndarray]:
        C = sc.alpha[None, :] / n
        w = np.diag(sc.gamma / n)
        return _joint_zeros(
            n, T, d_x, d_u,
            JQ=np.kron(w, sc.Q) + np.kron(C.T @ C, sc.Qbar), JR=np.kron(w, sc.R) + np.kron(C.T @ C, sc.Rbar),
            jq=((sc.gamma / n)[:, None] * (sc.r @ sc.Q.T)).reshape(1, -1)
            + np.kron(C, sc.qbar).reshape(T, -1),
            const=np.full(T, float(np.sum(sc.gamma * np.einsum("id,de,ie->i", sc.r, sc.Q, sc.r))) / n)
            + np.einsum("td,de,te->t", sc.s, Qbar_in, sc.s))

    t.update(Q=sc.Q, R=sc.R, F=sc.alpha[:, None].copy(), Qf=sc.Qbar, Rf=sc.Rbar, qf=sc.qbar.copy(),
             labels=("alpha",), table="cost", joint=joint)
    return Term(**t)


def feature_set_term(sc: Scenario, alpha: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray, s: np.ndarray,
                     name: str) -> Term:
    """An extra set of influence factors with cost |X - s_t|_Qbar + |U|_Rbar (s: (T, d_x))."""
    n, T = sc.n, sc.T
    t = _zeros_term(name, "all", n, T, sc.d_x, sc.d_u, 1)
    q = s @ Qbar.T

    def joint() -> dict[str, np.ndarray]:
        C = alpha[None, :] / n
        return _joint_zeros(n, T, sc.d_x, sc.d_u, JQ=np.kron(C.T @ C, Qbar), JR=np.kron(C.T @ C, Rbar),
                            jq=np.kron(C, q).reshape(T, -1), const=np.einsum("td,de,te->t", s, Qbar, s))

    t.update(F=alpha[:, None].copy(), Qf=Qbar, Rf=Rbar, qf=q, labels=(name,), joint=joint)
    return Term(**t)


def dominant(values: np.ndarray, k: int | None, tol: float = 1e-12) -> np.ndarray:
    """Indices of the k largest values (all non-negligible ones when k is None), largest first."""
    order = np.argsort(-values, kind="stable")
    keep = order[values[order] > tol * max(1.0, float(np.abs(values).max(initial=0.0)))]
    return keep if k is None else keep[:k]


def cohesive_term(sc: Scenario, adjacency: np.ndarray, weight: float, W: np.ndarray,
                  k: int | None = None) -> Term:
    """(w/n) x' (L (x) W) x of eq. (general_cost_cohesive), spectrally truncated to k features."""
    n, T, d_x = sc.n, sc.T, sc.d_x
    Lg = laplacian(adjacency)
    lam, V = np.linalg.eigh(Lg)
    keep = dominant(lam, k)
    f = keep.size
    t = _zeros_term("cohesive", "all", n, T, d_x, sc.d_u, f)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is Term's clear error
        Qf = scipy.linalg.block_diag(*[weight * lam[j] * W for j in keep]) if f else t["Qf"]
    t.update(joint=lambda: _joint_zeros(n, T, d_x, sc.d_u, JQ=(weight / n) * np.kron(Lg, W)),
             F=np.sqrt(n) * V[:, keep], Qf=Qf, labels=tuple(f"cohesive:lambda={lam[j]:.4g}" for j in keep))
    return Term(**t)


# ----------------------------------------------------------------------------- the problem


@dataclass(frozen=True)
class TeamProblem:
    """Common (A, B), the agents, and the terms of the cost. x0, r: (n, d_x); gamma: (n,)."""

    A: np.ndarray
    B: np.ndarray
    T: int
    gamma: np.ndarray
    x0: np.ndarray
    r: np.ndarray
    Q_ref: np.ndarray  # the weight of the local references: local linear term gamma_i Q_ref r_i
    terms: tuple[Term, ...]
    seed: int = 0
    noise_std: float = 0.0

    @property
    def n(self) -> int:
        return int(self.gamma.size)

    def stage(self, attr: str) -> np.ndarray:
        """Sum over terms of ``attr`` (Q, R, N, JQ, JR or JN) per stage: (T, ...)."""
        first = getattr(self.terms[0], attr)
        out = np.zeros((self.T, *first.shape))
        for term in self.terms:
            out[term.active(self.T)] += getattr(term, attr)
        return out

    def features(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F (n, f), Qf (T, f d_x, f d_x), Rf (T, f d_u, f d_u), Nf (T, f d_x, f d_u), qf (T, f d_x))."""
        d_x, d_u, T = self.A.shape[0], self.B.shape[1], self.T
        F = np.hstack([t.F for t in self.terms])
        f = F.shape[1]
        Qf = np.zeros((T, f * d_x, f * d_x))
        Rf = np.zeros((T, f * d_u, f * d_u))
        Nf = np.zeros((T, f * d_x, f * d_u))
        qf = np.zeros((T, f * d_x))
        j = 0
        for t in self.terms:
            m = t.F.shape[1]
            on = t.active(T)
            sx, su = slice(j * d_x, (j + m) * d_x), slice(j * d_u, (j + m) * d_u)
            Qf[on, sx, sx] += t.Qf
            Rf[on, su, su] += t.Rf
            Nf[on, sx, su] += t.Nf
            qf[on, sx] += t.qf[on]
            j += m
        return F, Qf, Rf, Nf, qf

    def feature_joint(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint (JQ, JR, JN) per stage of the *feature* form (truncated): the model the controller solves."""
        n, d_x, d_u = self.n, self.A.shape[0], self.B.shape[1]
        F, Qf, Rf, Nf, _ = self.features()
        Cx, Cu = np.kron(F, np.eye(d_x)) / n, np.kron(F, np.eye(d_u)) / n
        g = np.diag(self.gamma / n)
        JQ = np.einsum("ab,tij->taibj", g, self.stage("Q")).reshape(self.T, n * d_x, n * d_x)
        JR = np.einsum("ab,tij->taibj", g, self.stage("R")).reshape(self.T, n * d_u, n * d_u)
        JN = np.einsum("ab,tij->taibj", g, self.stage("N")).reshape(self.T, n * d_x, n * d_u)
        return JQ + Cx @ Qf @ Cx.T, JR + Cu @ Rf @ Cu.T, JN + Cx @ Nf @ Cu.T


def true_cost(prob: TeamProblem, x: np.ndarray, u: np.ndarray) -> float:
    """The team cost of trajectories x (T, n, d_x), u (T, n, d_u) from the terms' joint forms."""
    X, U = x.reshape(prob.T, -1), u.reshape(prob.T, -1)
    total = 0.0
    for t in prob.terms:
        on = t.active(prob.T)
        Xo, Uo = X[on], U[on]
        total += float(np.einsum("ti,ij,tj->", Xo, t.JQ, Xo) + np.einsum("ti,ij,tj->", Uo, t.JR, Uo)
                       + 2 * np.einsum("ti,ij,tj->", Xo, t.JN, Uo) - 2 * np.einsum("ti,ti->", t.jq[on], Xo)
                       + t.const[on].sum())
    return total


def rollout(prob: TeamProblem, ctrl: Any) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop trajectories x (T, n, d_x), u (T, n, d_u) with the scenario's noise."""
    n, T, d_x = prob.n, prob.T, prob.A.shape[0]
    x = np.empty((T, n, d_x))
    u = np.zeros((T, n, prob.B.shape[1]))
    w = team_noise(prob.seed, n, T, d_x, prob.noise_std)
    x[0] = prob.x0
    for k in range(T):
        u[k] = ctrl.team_action(k, x[k])
        if k < T - 1:
            x[k + 1] = x[k] @ prob.A.T + u[k] @ prob.B.T + w[k]
    return x, u


def batch_optimum(prob: TeamProblem) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop optimum of the true cost by one linear solve over all (T-1) n d_u actions (no Riccati).

    An independent oracle for noise-free problems: the cost is quadratic in the stacked actions.
    """
    n, T, d_x, d_u = prob.n, prob.T, prob.A.shape[0], prob.B.shape[1]
    m = (T - 1) * n * d_u

    def traj(U: np.ndarray, with_x0: bool) -> tuple[np.ndarray, np.ndarray]:
        u = np.zeros((T, n, d_u))
        u[:-1] = U.reshape(T - 1, n, d_u)
        x = np.empty((T, n, d_x))
        x[0] = prob.x0 if with_x0 else 0.0
        for k in range(T - 1):
            x[k + 1] = x[k] @ prob.A.T + u[k] @ prob.B.T
        return x, u

    # Affine map U -> (x, u): columns of the linear part and the free response.
    x_free, _ = traj(np.zeros(m), True)
    cols = [traj(e, False) for e in np.eye(m)]
    Lx = np.stack([c[0].reshape(-1) for c in cols], axis=1)
    Lu = np.stack([c[1].reshape(-1) for c in cols], axis=1)
    H = np.zeros((m, m))
    b = np.zeros(m)
    xf = x_free.reshape(T, -1)
    for t in prob.terms:
        for k in np.flatnonzero(t.active(T)):
            sx, su = slice(k * n * d_x, (k + 1) * n * d_x), slice(k * n * d_u, (k + 1) * n * d_u)
            Ax, Au = Lx[sx], Lu[su]
            H += Ax.T @ t.JQ @ Ax + Au.T @ t.JR @ Au + Ax.T @ t.JN @ Au + Au.T @ t.JN.T @ Ax
            b += Ax.T @ (t.JQ @ xf[k] - t.jq[k]) + Au.T @ t.JN.T @ xf[k]
    U = np.linalg.solve(0.5 * (H + H.T), -b)
    return traj(U, True)
