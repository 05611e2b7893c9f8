"""Multiple features (Section 4B): f deep states, the gamma-orthogonal decomposition, cohesion.

A *feature* j is a vector of factors F[:, j] in R^n with deep state X^j = (1/n) sum_i F_ij x_i and
deep action U^j (the scenario's alpha is feature 0). The team cost per stage is

    (1/n) sum_i gamma_i (|x_i - r_i|_Q + |u_i|_R + 2 x_i' N u_i)
        + |X|_{Qf} - 2 qf_t' X + |U|_{Rf} + 2 X' Nf U,          X = (X^1, ..., X^f) stacked,

with every agent on the same (A, B). Each :class:`Term` adds to it in two forms: its exact joint
form over all n agents (for the oracle and for evaluating the true cost), and its feature form
(possibly truncated to k dominant features) for the decomposition.

Derivation (exact for any feature set). Take <a, b> = (1/n) sum_i gamma_i a_i b_i on R^n. The deep
states are X^j = <F_j / gamma, x>, so they only see the projection of x onto V = span{F_j / gamma}.
Let E (n, p) be a gamma-orthonormal basis of V, (1/n) E' diag(gamma) E = I_p, and Z = (1/n) E'
diag(gamma) x its coordinates (p "orthogonalized features"); then X = C' Z for a (f, p) matrix C'
(C' = U_p Lambda_p^{1/2} from the Gram matrix M = (1/n) F' diag(1/gamma) F = U Lambda U', with
p = rank M; C' = diag(M)^{1/2} when the features are already gamma-orthogonal). The gauge
dx_i = x_i - sum_m E_im Z^m (likewise u, r) is orthogonal to V, so the cross terms vanish:

    (1/n) sum gamma_i |x_i - r_i|_Q = (1/n) sum gamma_i |dx_i - dr_i|_Q + sum_m |Z^m - Z_r^m|_Q.

The team problem is n local problems with the common weights (Q, R, N) and one global problem over
Z (p d_x <= f d_x, independent of n) with dynamics I (x) A, I (x) B and weights
I (x) Q + (C (x) I) Qf (C' (x) I) (likewise R, N). The local laws are linear with shared
operators, so dx stays orthogonal to V: the decomposition is the optimum. When groups of features
are gamma-orthogonal to each other and not coupled by the cost, the global problem splits into
one problem per group (the f + 1 LQR problems of Section 4B for f orthogonal, separable features).

Cohesive cost (eq. general_cost_cohesive): (w/n) x' (L (x) W) x with L = sum_j lambda_j v_j v_j'
(spectral theorem) is the feature set F_j = sqrt(n) v_j with weights w lambda_j W; keeping the k
largest lambda_j is the truncated controller, exact at k = rank L.

Distributed runtime (``deepteams run --mode broadcast``): agent i registers its row F_i; the cloud
server publishes :func:`feature_public` (M and (1/n) sum_i F_i r_i') and, every step, the f feature
deep states :func:`feature_deep`. :class:`FeatureGlobal` is everything built from those public
numbers; :class:`FeatureAgentController` is agent i's row of :class:`Decomposition`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from scipy.sparse.csgraph import connected_components

from deepteams.common.control.riccati import Gains, check_finite, check_gains, corrections
from deepteams.common.errors import ConfigError, DimensionError, ProtocolError
from deepteams.common.model.graphs import laplacian
from deepteams.common.model.graphs import weighted as graph_adjacency
from deepteams.common.model.parse import require_psd
from deepteams.common.model.scenario import Scenario
from deepteams.common.model.team_problem import (
    TeamProblem,
    Term,
    base_term,
    batch_optimum,
    cohesive_term,
    dominant,
    feature_set_term,
    rollout,
    true_cost,
)
from deepteams.common.runtime.results import Result

__all__ = [
    "Term", "TeamProblem", "Decomposition", "JointTeamLQ", "FeaturePublic", "feature_public",
    "feature_deep", "FeatureGlobal", "FeatureAgentController", "graph_adjacency", "laplacian",
    "riccati_cross", "base_term", "feature_set_term", "cohesive_term", "problem_from_scenario",
    "true_cost", "rollout", "batch_optimum", "dominant", "simulate_team", "simulate_features", "cost_gap",
]

METHODS = ("decomposed", "centralized")


# ----------------------------------------------------------------------------- Riccati


def riccati_cross(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, N: np.ndarray) -> Gains:
    """Time-varying recursion for stage costs |x|_{Q_t} + |u|_{R_t} + 2 x' N_t u.

    Q (T, d_x, d_x); R (T-1, d_u, d_u), N (T-1, d_x, d_u). With S = R + B'PB:
    theta = -S^{-1}(B'PA + N'), P_t = Q_t + A'PA + (A'PB + N) theta, L = S^{-1} B'; the
    corrections g_t = (A + B theta_t)' g_{t+1} + q_t of common.riccati are unchanged.
    """
    T, d_x = Q.shape[0], A.shape[0]
    d_u = B.shape[1]
    P = np.empty((T, d_x, d_x))
    theta = np.empty((T - 1, d_u, d_x))
    L = np.empty((T - 1, d_u, d_x))
    closed = np.empty((T - 1, d_x, d_x))
    P[T - 1] = Q[T - 1]
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow: the ConfigError below
        for k in range(T - 2, -1, -1):
            Pn = P[k + 1]
            S = R[k] + B.T @ Pn @ B
            S = 0.5 * (S + S.T)
            rhs = B.T @ Pn @ A + N[k].T
            check_finite(k, S, rhs)  # before cho_factor/cho_solve: their ValueError traceback
            try:
                cho = scipy.linalg.cho_factor(S)
            except np.linalg.LinAlgError as exc:
                raise ConfigError("cost", f"the action weight of step {k + 1} is not positive "
                                          "definite") from exc
            theta[k] = -scipy.linalg.cho_solve(cho, rhs)
            L[k] = scipy.linalg.cho_solve(cho, B.T)
            closed[k] = A + B @ theta[k]
            Pk = Q[k] + A.T @ Pn @ A + (A.T @ Pn @ B + N[k]) @ theta[k]
            P[k] = 0.5 * (Pk + Pk.T)
        check_gains(P, theta, L)  # S and the right-hand sides were checked above, step by step
    return Gains(P=P, theta=theta, L=L, closed=closed)


def _psd_check(M: np.ndarray, where: str, what: str, definite: bool) -> None:
    require_psd(M, where, definite=definite, what=f" ({what})")


def _convex(Q: np.ndarray, R: np.ndarray, N: np.ndarray, where: str, what: str) -> None:
    """Stage weights [[Q, N], [N', R]] PSD with R PD, for every stage (R, N: decision stages)."""
    for k in range(Q.shape[0]):
        if k < R.shape[0]:
            _psd_check(R[k], where, f"{what}: the action weight at step {k + 1}", True)
            schur = Q[k] - N[k] @ np.linalg.solve(R[k], N[k].T)
            _psd_check(schur, where, f"{what}: the stage weight at step {k + 1}", False)
        else:
            _psd_check(Q[k], where, f"{what}: the final state weight", False)


@dataclass(frozen=True)
class FeaturePublic:
    """What the cloud server computes from the registered (F_i, gamma_i, r_i), in agent order.

    M (f, f): the Gram matrix (1/n) sum_i F_i F_i' / gamma_i of the features in <.,.>_gamma
    (the multi-feature mu); FR (f, d_x): the feature references (1/n) sum_i F_i r_i'.
    """

    n: int
    M: np.ndarray
    FR: np.ndarray

    @property
    def f(self) -> int:
        return int(self.M.shape[0])

    def to_vector(self) -> np.ndarray:
        """[f, then M (f f), then FR (f d_x)]."""
        return np.concatenate([[float(self.f)], self.M.reshape(-1), self.FR.reshape(-1)])

    @staticmethod
    def from_vector(v: Any, n: int, f: int, d_x: int) -> FeaturePublic:
        """Inverse of :meth:`to_vector`; ProtocolError when it does not fit f features in R^d_x."""
        v = np.asarray(v, dtype=float).reshape(-1)
        want = 1 + f * f + f * d_x
        if v.size != want or v[0] != f:
            found = int(v[0]) if v.size and np.isfinite(v[0]) else "?"
            raise ProtocolError(f"feature parameters: expected {want} numbers for f = {f} features "
                                f"of d_x = {d_x}, found {v.size} (f = {found})")
        if not np.isfinite(v).all():
            raise ProtocolError("feature parameters: entries must be finite numbers")
        M = v[1:1 + f * f].reshape(f, f).copy()
        if not np.allclose(M, M.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(M).max(initial=0.0)))):
            raise ProtocolError("feature parameters: the Gram matrix M is not symmetric")
        return FeaturePublic(n=n, M=M, FR=v[1 + f * f:].reshape(f, d_x).copy())


def feature_public(F: np.ndarray, gamma: np.ndarray, r: np.ndarray) -> FeaturePublic:
    """:class:`FeaturePublic` from the factors F (n, f), gamma (n,) and references r (n, d_x)."""
    F, gamma, r = (np.asarray(a, dtype=float) for a in (F, gamma, r))
    n = gamma.size
    for name, a, shape in (("F", F, (n, F.shape[-1])), ("r", r, (n, r.shape[-1]))):
        if a.shape != shape:
            raise DimensionError(name, shape, a.shape)
    return FeaturePublic(n=n, M=(F / gamma[:, None]).T @ F / n, FR=F.T @ r / n)


def feature_deep(contrib: np.ndarray) -> np.ndarray:
    """Feature deep states X^j = (1/n) sum_i F_ij x_i, summed in agent order: (n, f, d) -> (f, d).

    ``contrib`` holds agent i's contributions F_ij x_i; the cloud server calls this every step.
    """
    return contrib.sum(axis=0) / contrib.shape[0]


class FeatureGlobal:
    """The public part of the decomposition: the feature groups, their global LQ, the local Riccati.

    Built from the problem's weights (public: the scenario file) and the aggregates of
    :class:`FeaturePublic` only, never from any agent's factors. Per group: the features J, the
    map Tm (|J|, p) with E = diag(1/gamma) F_J Tm and Z = Tm' X_J, and the global gains.
    """

    def __init__(self, prob: TeamProblem, public: FeaturePublic, tol: float = 1e-10) -> None:
        n, T = public.n, prob.T
        A, B = prob.A, prob.B
        d_x, d_u = A.shape[0], B.shape[1]
        Qs, Rs, Ns = prob.stage("Q"), prob.stage("R")[:-1], prob.stage("N")[:-1]
        where = ", ".join(sorted({t.table for t in prob.terms if t.table != "cost"})) or "cost"
        _convex(Qs, Rs, Ns, where, "the local problem")
        _, Qf, Rf, Nf, qf = prob.features()
        f = sum(t.F.shape[1] for t in prob.terms)
        if public.f != f:
            raise DimensionError("features", (f, f), public.M.shape)
        M = public.M  # Gram matrix of the features in <.,.>_gamma
        scale = max(1.0, float(np.abs(np.diag(M)).max(initial=0.0)))
        couple = np.abs(M) > tol * scale
        for W, dx_, du_ in ((Qf, d_x, d_x), (Rf, d_u, d_u), (Nf, d_x, d_u)):
            blocks = np.abs(W).reshape(T, f, dx_, f, du_).max(axis=(0, 2, 4))
            couple |= (blocks > 0) | (blocks.T > 0)
        couple &= (np.diag(M) > tol * scale)[:, None] & (np.diag(M) > tol * scale)[None, :]
        _, comp = connected_components(couple, directed=False)
        labels = [lab for t_ in prob.terms for lab in (t_.labels or ("?",) * t_.F.shape[1])]
        self.groups: list[dict[str, Any]] = []
        Ix, Iu = np.eye(d_x), np.eye(d_u)
        for c in np.unique(comp):
            J = np.flatnonzero((comp == c) & (np.diag(M) > tol * scale))
            if J.size == 0:
                continue  # a zero feature: it has no deep state
            Mc = M[np.ix_(J, J)]
            if np.allclose(Mc, np.diag(np.diag(Mc)), atol=tol * scale):
                Ct = np.diag(np.sqrt(np.diag(Mc)))  # X = Ct Z: the features were gamma-orthogonal
                Tm = np.diag(1.0 / np.sqrt(np.diag(Mc)))
            else:
                lam, U = np.linalg.eigh(Mc)
                keep = lam > tol * max(1.0, lam.max())
                lam, U = lam[keep], U[:, keep]
                Ct = U * np.sqrt(lam)[None, :]
                Tm = U / np.sqrt(lam)[None, :]
            p = Tm.shape[1]
            Kx, Ku = np.kron(Ct, Ix), np.kron(Ct, Iu)
            sx = np.concatenate([np.arange(j * d_x, (j + 1) * d_x) for j in J])
            su = np.concatenate([np.arange(j * d_u, (j + 1) * d_u) for j in J])
            Ip = np.eye(p)
            Qz = np.stack([np.kron(Ip, Qs[t]) + Kx.T @ Qf[t][np.ix_(sx, sx)] @ Kx for t in range(T)])
            Rz = np.array([np.kron(Ip, Rs[t]) + Ku.T @ Rf[t][np.ix_(su, su)] @ Ku
                           for t in range(T - 1)]).reshape(T - 1, p * d_u, p * d_u)
            Nz = np.array([np.kron(Ip, Ns[t]) + Kx.T @ Nf[t][np.ix_(sx, su)] @ Ku
                           for t in range(T - 1)]).reshape(T - 1, p * d_x, p * d_u)
            what = "global problem of features " + ", ".join(labels[j] for j in J)
            _convex(Qz, Rz, Nz, where, what)
            zr = Tm.T @ public.FR[J]  # (p, d_x) reference coordinates (1/n) E' diag(gamma) r
            qz = (np.kron(Ip, prob.Q_ref) @ zr.reshape(-1))[None, :] + qf[:, sx] @ Kx
            gains = riccati_cross(np.kron(Ip, A), np.kron(Ip, B), Qz, Rz, Nz)
            self.groups.append({"Tm": Tm, "Ct": Ct, "zr": zr, "gains": gains, "g": corrections(gains, qz),
                                "features": J})
        self.global_sizes = [grp["Tm"].shape[1] * d_x for grp in self.groups]
        self.local = riccati_cross(A, B, Qs, Rs, Ns)
        self.n, self.T, self.d_x, self.d_u, self.Q_ref = n, T, d_x, d_u, prob.Q_ref

    def rows(self, F: np.ndarray, gamma: np.ndarray) -> list[np.ndarray]:
        """Per group, the rows of E = diag(1/gamma) F_J Tm for factors F (m, f), gamma (m,)."""
        return [(F[:, grp["features"]] / gamma[:, None]) @ grp["Tm"] for grp in self.groups]

    def local_corrections(self, dr: np.ndarray) -> np.ndarray:
        """(T, m, d_x) local corrections from projected references dr (m, d_x), constant in time."""
        q = dr @ self.Q_ref.T
        G = np.empty((self.T, *dr.shape))
        G[self.T - 1] = q
        for k in range(self.T - 2, -1, -1):
            G[k] = G[k + 1] @ self.local.closed[k] + q
        return G

    def projected(self, r: np.ndarray, E: list[np.ndarray]) -> np.ndarray:
        """dr = r - sum_groups E Z_r: references (m, d_x) with the feature part removed."""
        dr = np.array(r, dtype=float, copy=True)
        for Eg, grp in zip(E, self.groups, strict=True):
            dr -= Eg @ grp["zr"]
        return dr

    def global_action(self, k: int, grp: dict[str, Any], Z: np.ndarray) -> np.ndarray:
        """W (p, d_u): the group's global action from its coordinates Z (p, d_x) at step k."""
        gains, gz = grp["gains"], grp["g"]
        W = gains.theta[k] @ Z.reshape(-1) + gains.L[k] @ gz[k + 1]
        return W.reshape(Z.shape[0], self.d_u)


class Decomposition:
    """The decomposed optimal law: one local Riccati (all agents) and one per feature group."""

    def __init__(self, prob: TeamProblem, tol: float = 1e-10) -> None:
        g = prob.gamma
        F = prob.features()[0]
        self.core = core = FeatureGlobal(prob, feature_public(F, g, prob.r), tol)
        self.n, self.T, self.d_u = prob.n, prob.T, core.d_u
        self.groups = core.groups
        self.E_groups = core.rows(F, g)
        self.E = np.hstack(self.E_groups) if self.groups else np.zeros((prob.n, 0))
        self.global_sizes = core.global_sizes
        self.local = core.local
        # Local problem: dx_i = (I - proj) x_i, references projected the same way.
        self.g_local = core.local_corrections(core.projected(prob.r, self.E_groups))
        self.gamma = g

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        """x (n, d_x) -> u (n, d_u) at 0-based step k."""
        if k >= self.T - 1:
            return np.zeros((self.n, self.d_u))
        u = np.zeros((self.n, self.d_u))
        dx = x.copy()
        for E, grp in zip(self.E_groups, self.groups, strict=True):
            Z = E.T @ (self.gamma[:, None] * x) / self.n  # (p, d_x)
            dx -= E @ Z
            u += E @ self.core.global_action(k, grp, Z)
        return u + dx @ self.local.theta[k].T + self.g_local[k + 1] @ self.local.L[k].T


class FeatureAgentController:
    """Agent i's share of :class:`Decomposition`: ``act(k, x_i, X) -> u_i``.

    From its private (F_i, gamma_i, r_i), the public aggregates (:class:`FeaturePublic`) and the
    f feature deep states X (f, d_x) the cloud server broadcasts; of ``prob`` it reads only the
    weights and dynamics (the scenario file). Z = Tm' X_J per group equals (1/n) E' diag(gamma) x.
    """

    def __init__(self, prob: TeamProblem, public: FeaturePublic, F_i: np.ndarray, gamma: float,
                 r: np.ndarray) -> None:
        self.core = core = FeatureGlobal(prob, public)
        F_i = np.asarray(F_i, dtype=float).reshape(1, -1)
        if F_i.shape[1] != public.f:
            raise DimensionError("features", (public.f,), (F_i.shape[1],))
        self.E = core.rows(F_i, np.array([float(gamma)]))
        self.g_local = core.local_corrections(core.projected(np.asarray(r, dtype=float)[None, :], self.E))
        self.T, self.d_u = prob.T, core.d_u
        self.A, self.B = prob.A, prob.B
        self.last_slack = 0.0
        self._plan: list[tuple[np.ndarray, np.ndarray]] = []  # per group (Z, W) of the last act

    def agent_action(self, k: int, x: np.ndarray, X: np.ndarray) -> np.ndarray:
        """u_i (d_u,) at step k from the own state x (d_x,) and the feature deep states X (f, d_x)."""
        if k >= self.T - 1:
            return np.zeros(self.d_u)
        u = np.zeros((1, self.d_u))
        dx = np.asarray(x, dtype=float)[None, :].copy()
        self._plan = []
        for E, grp in zip(self.E, self.core.groups, strict=True):
            Z = grp["Tm"].T @ X[grp["features"]]  # (p, d_x)
            W = self.core.global_action(k, grp, Z)
            self._plan.append((Z, W))
            dx -= E @ Z
            u += E @ W
        loc = self.core.local
        return (u + dx @ loc.theta[k].T + self.g_local[k + 1] @ loc.L[k].T)[0]

    def predict(self, k: int, X: np.ndarray) -> np.ndarray:
        """X_{k+1} from the last :meth:`act`: X_J = Ct Z and U_J = Ct W per group (the local parts
        are gamma-orthogonal to the features, so they add nothing), X_J <- Ct (Z A' + W B')."""
        out = np.zeros_like(X)
        for (Z, W), grp in zip(self._plan, self.core.groups, strict=True):
            out[grp["features"]] = grp["Ct"] @ (Z @ self.A.T + W @ self.B.T)
        return out


class JointTeamLQ:
    """The oracle: one Riccati recursion over the joint state (n d_x), from the terms' joint forms.

    ``model=True`` uses the feature form (the truncated problem the decomposition solves) instead.
    """

    def __init__(self, prob: TeamProblem, model: bool = False) -> None:
        n = prob.n
        A, B = np.kron(np.eye(n), prob.A), np.kron(np.eye(n), prob.B)
        if model:
            JQ, JR, JN = prob.feature_joint()
        else:
            JQ, JR, JN = prob.stage("JQ"), prob.stage("JR"), prob.stage("JN")
        jq = np.zeros((prob.T, n * prob.A.shape[0]))
        for t in prob.terms:
            on = t.active(prob.T)
            jq[on] += t.jq[on]
        self.gains = riccati_cross(A, B, JQ, JR[:-1], JN[:-1])
        self.g = corrections(self.gains, jq)
        self.n, self.T, self.d_u = n, prob.T, prob.B.shape[1]

    def team_action(self, k: int, x: np.ndarray) -> np.ndarray:
        if k >= self.T - 1:
            return np.zeros((self.n, self.d_u))
        return (self.gains.theta[k] @ x.reshape(-1) + self.gains.L[k] @ self.g[k + 1]).reshape(self.n, -1)


# ----------------------------------------------------------------------------- scenarios


def refuse_unsupported(sc: Scenario, what: str) -> None:
    if sc.constraints is not None:
        raise ConfigError(
            "constraints",
            f"{what} is solved for the unconstrained problem only (Problem 1): the bounds of Theorems 2 "
            "and 3 split one box between one global action and the local ones, and no such split has "
            "been derived for the f coupled feature actions (and soft structural terms) yet")


def feature_terms(sc: Scenario, k: int | str | None = None) -> list[Term]:
    """Terms of the ``[features]`` table: ``sets`` (extra factor sets) and ``cohesive``.

    ``k`` (the number of dominant cohesive features kept): None reads ``features.k`` (default
    ``"all"``); an integer or ``"all"`` overrides it.
    """
    table = sc.tables.features
    if table is None:
        return []
    terms = [feature_set_term(sc, fs.alpha, fs.Qbar, fs.Rbar, fs.s, fs.name) for fs in table.sets]
    if table.cohesive is not None:
        c = table.cohesive
        adj = graph_adjacency(c.graph, sc.n, "features.cohesive.graph")
        kk = table.k if k is None or k == "all" else int(k)
        terms.append(cohesive_term(sc, adj, c.weight, c.W, kk))
    return terms


def problem_from_scenario(sc: Scenario, extra: list[Term] | tuple[Term, ...] = ()) -> TeamProblem:
    """The scenario's base cost plus the given terms, as one :class:`TeamProblem`."""
    return TeamProblem(A=sc.A, B=sc.B, T=sc.T, gamma=sc.gamma, x0=sc.x0, r=sc.r, Q_ref=sc.Q,
                       terms=(base_term(sc), *extra), seed=sc.seed, noise_std=sc.noise_std)


def simulate_team(prob: TeamProblem, method: str = "decomposed", *, name: str = "") -> Result:
    """Run a :class:`TeamProblem`; the cost is always the true (untruncated) team cost."""
    if method not in METHODS:
        raise ConfigError("method", f"expected one of {', '.join(METHODS)} here, found {method!r}")
    t0 = time.perf_counter()
    if method == "decomposed":
        ctrl: Any = Decomposition(prob)
        extra = {"global_sizes": ctrl.global_sizes, "features": int(sum(t.F.shape[1] for t in prob.terms))}
    else:
        ctrl, extra = JointTeamLQ(prob), {}
    x, u = rollout(prob, ctrl)
    alpha = prob.terms[0].F[:, 0]
    xbar = np.einsum("i,tid->td", alpha, x) / prob.n
    return Result(method=method, x=x, u=u, xbar=xbar, cost=true_cost(prob, x, u), max_violation=0.0,
                  wall_s=time.perf_counter() - t0, extra=extra)


def simulate_features(sc: Scenario, method: str = "decomposed", k: int | str | None = None) -> Result:
    """Run a scenario with a ``[features]`` table (k: dominant cohesive features, default features.k)."""
    refuse_unsupported(sc, "[features]")
    return simulate_team(problem_from_scenario(sc, feature_terms(sc, k)), method)


def cost_gap(sc: Scenario, ks: list[int],
             terms_for: Any = None) -> tuple[float, list[tuple[int, float, float]]]:
    """The optimum and (k, cost of the truncated controller, relative gap) for each k.

    The truncated controller solves the problem with k dominant features; its cost is the true
    team cost (full Laplacian or full H). ``terms_for(sc, k)`` builds the terms (default
    :func:`feature_terms`; k = "all" keeps all).
    """
    build = terms_for or feature_terms
    opt = simulate_team(problem_from_scenario(sc, build(sc, "all")), "centralized").cost
    rows = []
    for k in ks:
        prob = problem_from_scenario(sc, build(sc, k))
        x, u = rollout(prob, Decomposition(prob))
        c = true_cost(prob, x, u)  # joint forms are never truncated
        rows.append((k, c, (c - opt) / abs(opt)))
    return opt, rows
