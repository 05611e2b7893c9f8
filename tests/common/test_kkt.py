"""Constrained optimality, checked independently of piqp: the KKT conditions of every
receding-horizon QP that a constrained simulation solves.

Each local (Problem 3) and global (Problem 4) QP that ``simulate`` solves is recorded as it is
solved (the real piqp runs; the spy only keeps its inputs and outputs). The test then writes the
problem the QP stands for from the model alone, in its non-condensed form (docstring of
common/control/rhc.py, with the code's 1/2 z'Pz + c'z scaling)::

    min  1/2 sum_tau (|y_tau|_Q - 2 q_tau' y_tau + |v_{tau-1}|_R) + penalty * sum sigma
    s.t. y_{tau+1} = A y_tau + B v_tau (y_0 given),  v_lo <= v <= v_hi,
         y_lo - sigma <= y <= y_hi + sigma,  sigma >= 0,

with variables (v, y, sigma) (sigma from the returned plan: the smallest slack it needs), and
checks the returned solution against it: primal feasibility (the plan obeys the dynamics and
the boxes, the reported slack is the plan's), and multipliers, free for the dynamics and
nonnegative for the inequalities, that make the Lagrangian stationary while vanishing on
constraints with room (stationarity, dual feasibility, complementarity). The multipliers are
found by bounded least squares (scipy's lsq_linear) on both sets of equations at once; a point
of a convex QP that satisfies them is its optimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from deepteams.common.control import qp, rhc
from deepteams.common.model.generate import random_scenario, random_tables
from deepteams.common.model.scenario import from_dict, load
from deepteams.common.simulate import simulate

STATIONARY = 1e-8  # residual of the Lagrangian's gradient, relative to the largest gradient entry
COMPLEMENTARY = 1e-7  # multiplier times relative gap, same units


@dataclass
class Solved:
    """One solved horizon QP: the model, the data of this step, and what the solver returned."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    v_box: tuple[np.ndarray, np.ndarray]
    y_box: tuple[np.ndarray, np.ndarray]
    penalty: float
    y0: np.ndarray
    q: np.ndarray  # (h, d_x)
    v: np.ndarray  # (h, d_u)
    y: np.ndarray  # (h, d_x)
    slack: float
    what: str
    fast: bool = False  # answered by the exact fast path (common/control/rhc.py), not by piqp
    price: np.ndarray | None = None  # (h d_u,) linear term on v (the tight split's price)


def _free(side: np.ndarray) -> np.ndarray:
    return np.where(np.abs(side) >= 0.5 * rhc.FAR, np.sign(side) * np.inf, side)


def _row(side: np.ndarray, i: int) -> np.ndarray:
    return (side[i] if np.ndim(side) == 2 else side).copy()


@pytest.fixture
def solved_qps(monkeypatch: pytest.MonkeyPatch) -> list[Solved]:
    """Every horizon QP answered during the test, by piqp or by the exact fast path.

    HorizonQP.solve (piqp, or its own fast path) with the RecedingHorizon that asked for it, and
    every row of RecedingHorizon.unconstrained_rows or stacked_rows found inside its boxes and of
    box_rows found to be a KKT point (the fast paths of the local problems, one agent or all
    agents at once):
    the returned point is that QP's answer, so it is checked like piqp's.
    """
    record: list[Solved] = []
    current: list[rhc.RecedingHorizon] = []
    act, solve = rhc.RecedingHorizon.first_action, rhc.HorizonQP.solve
    rows = rhc.RecedingHorizon.unconstrained_rows
    stacked = rhc.RecedingHorizon.stacked_rows
    box_rows = rhc.RecedingHorizon.box_rows

    def spy_act(self, k, y, q, *bounds, **kw):
        current.append(self)
        try:
            return act(self, k, y, q, *bounds, **kw)
        finally:
            current.pop()

    def spy_solve(self, y0, q, *bounds, **kw):
        v, y, slack = solve(self, y0, q, *bounds, **kw)
        o = current[-1]
        # The announced split gives each solve its own boxes per step (stacked over the horizon);
        # a state side at +-rhc.FAR stands for no bound.
        v_box = (bounds[0].v_lo.copy(), bounds[0].v_hi.copy()) if bounds else o.v_box
        y_box = (_free(bounds[0].y_lo), _free(bounds[0].y_hi)) if bounds else o.y_box
        price = kw.get("price")
        record.append(Solved(o.A, o.B, o.Q, o.R, v_box, y_box, o.penalty, y0.copy(), q.copy(),
                             v.copy(), y.copy(), slack, o.what,
                             price=None if price is None else price.copy()))
        return v, y, slack

    def keep(self, h, y0, ref, V, Y, ok, v_lo, v_hi, y_lo, y_hi, prices=None):
        for i in np.flatnonzero(ok):
            q = np.tile(self.Q @ ref[i], (h, 1))
            record.append(Solved(self.A, self.B, self.Q, self.R, (_row(v_lo, i), _row(v_hi, i)),
                                 (_free(_row(y_lo, i)), _free(_row(y_hi, i))), self.penalty,
                                 y0[i].copy(), q, V[i].reshape(h, -1).copy(),
                                 Y[i].reshape(h, -1).copy(), 0.0, self.what, fast=True,
                                 price=None if prices is None else prices[i].copy()))

    def spy_rows(self, h, y0, ref, v_lo, v_hi, y_lo, y_hi, offset=None):
        V, Y, ok = rows(self, h, y0, ref, v_lo, v_hi, y_lo, y_hi, offset=offset)
        # An offset of the minimizers is -P_v^{-1} p for the linear term p: p from the model.
        prices = None if offset is None else -offset[:, :V.shape[1]] @ _hessian(self, h).T
        keep(self, h, y0, ref, V, Y, ok, v_lo, v_hi, y_lo, y_hi, prices)
        return V, Y, ok

    def spy_stacked(self, h, y0, ref, lo, hi, offset=None):
        VY, ok = stacked(self, h, y0, ref, lo, hi, offset=offset)
        nv = h * self.B.shape[1]
        prices = None if offset is None else -offset[:, :nv] @ _hessian(self, h).T
        keep(self, h, y0, ref, VY[:, :nv], VY[:, nv:], ok, lo[..., :nv], hi[..., :nv], lo[..., nv:],
             hi[..., nv:], prices)
        return VY, ok

    def spy_box_rows(self, h, y0, ref, V0, v_lo, v_hi, y_lo, y_hi, **kw):
        V, Y, ok = box_rows(self, h, y0, ref, V0, v_lo, v_hi, y_lo, y_hi, **kw)
        keep(self, h, y0, ref, V, Y, ok, v_lo, v_hi, y_lo, y_hi, kw.get("price"))
        return V, Y, ok

    monkeypatch.setattr(rhc.RecedingHorizon, "first_action", spy_act)
    monkeypatch.setattr(rhc.HorizonQP, "solve", spy_solve)
    monkeypatch.setattr(rhc.RecedingHorizon, "unconstrained_rows", spy_rows)
    monkeypatch.setattr(rhc.RecedingHorizon, "stacked_rows", spy_stacked)
    monkeypatch.setattr(rhc.RecedingHorizon, "box_rows", spy_box_rows)
    return record


def _hessian(o, h: int) -> np.ndarray:
    """Gamma' (I (x) Q) Gamma + I (x) R over v_0..v_{h-1}, from the model (A, B, Q, R) alone."""
    d_x, d_u = o.B.shape
    Gam = np.zeros((h * d_x, h * d_u))
    for tau in range(h):
        for j in range(tau + 1):
            Gam[tau * d_x:(tau + 1) * d_x, j * d_u:(j + 1) * d_u] = (
                np.linalg.matrix_power(o.A, tau - j) @ o.B)
    return Gam.T @ np.kron(np.eye(h), o.Q) @ Gam + np.kron(np.eye(h), o.R)


def _per_step(side: np.ndarray, h: int, d: int) -> np.ndarray:
    """A box side stacked over the horizon: one box (d,) tiled, or per-step sides (h d,) as given."""
    return side if side.size == h * d else np.tile(side, h)


def kkt_residuals(s: Solved) -> dict[str, float]:
    """Primal infeasibility, stationarity residual (relative) and complementarity of one QP."""
    h, d_u = s.v.shape
    d_x = s.y.shape[1]
    nv, ny = h * d_u, h * d_x
    v, y = s.v.reshape(-1), s.y.reshape(-1)
    # The plan, re-simulated from the actions with the model.
    y_sim, prev = np.empty((h, d_x)), s.y0
    for tau in range(h):
        prev = s.A @ prev + s.B @ s.v[tau]
        y_sim[tau] = prev
    lo_v, hi_v = _per_step(s.v_box[0], h, d_u), _per_step(s.v_box[1], h, d_u)
    lo_y, hi_y = _per_step(s.y_box[0], h, d_x), _per_step(s.y_box[1], h, d_x)
    rows = np.flatnonzero(np.isfinite(lo_y) | np.isfinite(hi_y))  # one slack per bounded row
    sigma = np.maximum.reduce([np.zeros(rows.size), y[rows] - hi_y[rows], lo_y[rows] - y[rows]])
    ns = rows.size
    primal = max(
        float(np.abs(y_sim - s.y).max()),
        float(np.max(v - hi_v, initial=0.0)), float(np.max(lo_v - v, initial=0.0)),
        abs(s.slack - float(sigma.max(initial=0.0))),
    )
    # Gradient of the objective over w = (v, y, sigma).
    grad = np.concatenate([
        (s.v @ s.R.T).reshape(-1) + (0.0 if s.price is None else s.price),
        (s.y @ s.Q.T).reshape(-1) - s.q.reshape(-1),
        np.full(ns, s.penalty),
    ])
    nw = nv + ny + ns
    # Equalities E w = const: y_{tau+1} - A y_tau - B v_tau = 0.
    E = sp.hstack([-sp.kron(sp.eye(h), s.B), sp.eye(ny) - sp.kron(sp.eye(h, k=-1), s.A),
                   sp.csr_matrix((ny, ns))]).toarray()
    # Inequalities a'w <= b with their slack b - a'w at the solution.
    ineq_rows, gaps = [], []

    def ineq(index_coef: list[tuple[int, float]], gap: float) -> None:
        a = np.zeros(nw)
        for idx, c in index_coef:
            a[idx] = c
        ineq_rows.append(a)
        gaps.append(gap)

    for j in range(nv):
        if np.isfinite(hi_v[j]):
            ineq([(j, 1.0)], hi_v[j] - v[j])
        if np.isfinite(lo_v[j]):
            ineq([(j, -1.0)], v[j] - lo_v[j])
    for k, r in enumerate(rows):
        if np.isfinite(hi_y[r]):
            ineq([(nv + r, 1.0), (nv + ny + k, -1.0)], hi_y[r] + sigma[k] - y[r])
        if np.isfinite(lo_y[r]):
            ineq([(nv + r, -1.0), (nv + ny + k, -1.0)], y[r] - lo_y[r] + sigma[k])
        ineq([(nv + ny + k, -1.0)], sigma[k])
    G = np.array(ineq_rows).reshape(-1, nw)
    gaps_a = np.array(gaps)
    primal = max(primal, float(np.max(-gaps_a, initial=0.0)))
    size = 1.0 + np.abs(G @ np.concatenate([v, y, sigma]))
    return {"primal": primal, **multipliers(grad, E, G, gaps_a, size)}


def multipliers(grad: np.ndarray, E: np.ndarray, G: np.ndarray, gaps: np.ndarray,
                size: np.ndarray) -> dict[str, float]:
    """Stationarity and complementarity residuals of the best multipliers.

    grad + E' nu + G' lam = 0 (stationarity) and lam_i gap_i = 0 (complementarity), nu free and
    lam >= 0 (dual feasibility, by the bounds), as one bounded least-squares problem: the
    complementarity rows keep multipliers off constraints with room. Both residuals are in
    units of the largest gradient entry; gaps relative to the constraint's ``size``.
    """
    nw = grad.size
    scale = max(1.0, float(np.abs(grad).max()))
    n_eq, n_in = E.shape[0], G.shape[0]
    M = np.vstack([np.hstack([E.T, G.T]), np.hstack([np.zeros((n_in, n_eq)), np.diag(gaps / size)])])
    rhs = np.concatenate([-grad, np.zeros(n_in)]) / scale
    lb = np.concatenate([np.full(n_eq, -np.inf), np.zeros(n_in)])
    fit = lsq_linear(M / scale, rhs, bounds=(lb, np.full(n_eq + n_in, np.inf)), method="bvls",
                     tol=1e-15)
    r = M @ fit.x / scale - rhs
    lam = fit.x[n_eq:]
    return {"stationarity": float(np.abs(r[:nw]).max()), "complementarity": float(np.abs(r[nw:]).max()),
            "active": int((lam > 1e-9 * scale).sum())}


def check_all(record: list[Solved]) -> dict[str, int]:
    assert record, "no QP was solved"
    worst: dict[str, float] = {}
    active = {"local": 0, "global": 0}
    for s in record:
        res = kkt_residuals(s)
        for key in ("primal", "stationarity", "complementarity"):
            worst[key] = max(worst.get(key, 0.0), res[key])
        active["global" if "global" in s.what else "local"] += res["active"] > 0
    assert worst["primal"] <= 1e-8, worst
    assert worst["stationarity"] <= STATIONARY, worst
    assert worst["complementarity"] <= COMPLEMENTARY, worst
    return active


@pytest.mark.parametrize("name", ["example1-constrained", "example1-constrained-attacked"])
def test_every_qp_of_example1_constrained_satisfies_kkt(name: str, solved_qps: list[Solved]) -> None:
    sc = load(name, overrides={"team.n": 6, "team.T": 40})
    res = simulate(sc, "decomposed")
    assert res.max_violation == 0.0
    n_qp = len(solved_qps)
    # One local QP per agent and one global QP per step with a horizon left (h = min(H, T-1-k)).
    assert n_qp == (sc.n + 1) * (sc.T - 1)
    active = check_all(solved_qps)
    # The bounds bind: the check is about constrained optima, not unconstrained ones.
    assert active["local"] > 0 or active["global"] > 0, active
    # The fast paths' answers were checked, binding ones among them (active-set path).
    fast = sum(s.fast for s in solved_qps)
    assert fast > 0, fast
    assert sum(s.fast and kkt_residuals(s)["active"] > 0 for s in solved_qps) > 0


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("bounds", ["theorem2", "theorem3", "announced/theorem2", "announced/theorem3",
                                    "tight/theorem2", "tight/theorem3"])
def test_every_qp_of_random_constrained_runs_satisfies_kkt(seed: int, bounds: str,
                                                           solved_qps: list[Solved]) -> None:
    """State and action boxes, heterogeneous factors, random dynamics (announced: the local
    boxes of every solve are the ones the global plan announced)."""
    split, _, theorem = bounds.rpartition("/")
    tables = random_tables(np.random.default_rng(seed), n=4, T=10, H=4, constrained=theorem,
                           recursively_feasible=True)
    if split:
        tables["rhc"] = {**tables["rhc"], "bounds": split, "lambda": 0.1}
    if split == "tight":  # deep state boxes that bind: the price is not zero
        c = tables["constraints"]
        c["xbar_min"], c["xbar_max"] = [0.5 * v for v in c["x_min"]], [0.5 * v for v in c["x_max"]]
        tables["cost"]["Qbar"] = (20.0 * np.eye(2)).tolist()  # a far target: the deep box binds
    sc = from_dict(tables, name=f"random-{seed}")
    simulate(sc, "decomposed")
    assert len(solved_qps) == (sc.n + 1) * (sc.T - 1)
    check_all(solved_qps)
    if split == "tight":
        assert any(s.price is not None and np.abs(s.price).max() > 1e-6 for s in solved_qps)


def test_kkt_holds_when_the_state_box_is_infeasible(solved_qps: list[Solved]) -> None:
    """An unstable plant with tiny actions leaves its box: the slack is positive and the
    soft-constrained QPs must still be solved to optimality (sigma > 0 rows carry multipliers
    of the penalty)."""
    sc = from_dict(random_tables(np.random.default_rng(3), n=5, T=15, constrained="theorem2"))
    res = simulate(sc, "decomposed")
    assert res.max_slack > 0
    assert any(s.slack > 1e-6 for s in solved_qps)
    check_all(solved_qps)


def test_the_check_rejects_a_suboptimal_point(solved_qps: list[Solved]) -> None:
    """The oracle itself: moving the actions of a solved QP off the optimum (staying feasible)
    is detected as a stationarity violation."""
    sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 12})
    simulate(sc, "decomposed")
    s = next(q for q in solved_qps if "global" in q.what and q.v.shape[0] > 2)
    res = kkt_residuals(s)
    assert res["stationarity"] <= STATIONARY and res["complementarity"] <= COMPLEMENTARY
    lo, hi = s.v_box
    v = np.clip(0.9 * s.v, lo, hi)  # feasible: a box is convex and contains 0
    y, prev = np.empty_like(s.y), s.y0
    for tau in range(v.shape[0]):
        prev = s.A @ prev + s.B @ v[tau]
        y[tau] = prev
    moved = Solved(**{**s.__dict__, "v": v, "y": y})
    lo_y, hi_y = s.y_box
    moved.slack = float(np.max(np.maximum(0, np.maximum(y - hi_y, lo_y - y)), initial=0.0))
    res = kkt_residuals(moved)
    assert res["primal"] <= 1e-12
    assert max(res["stationarity"], res["complementarity"]) > 1e-4, res


@pytest.mark.slow
@pytest.mark.parametrize("bounds", ["theorem2", "theorem3"])
def test_kkt_on_many_random_scenarios(bounds: str, solved_qps: list[Solved]) -> None:
    """The same check over 8 more random scenarios per bound rule (up to 10 agents, longer runs)."""
    rng = np.random.default_rng(14)
    qps = 0
    for seed in rng.integers(0, 2**31 - 1, size=8):
        solved_qps.clear()
        n = int(rng.integers(2, 11))
        sc = random_scenario(int(seed), n=n, T=14, H=6, constrained=bounds, recursively_feasible=True)
        simulate(sc, "decomposed")
        assert len(solved_qps) == (sc.n + 1) * (sc.T - 1)
        check_all(solved_qps)
        qps += len(solved_qps)
    assert qps >= 8 * 3 * 13


# --- the centralized baseline -------------------------------------------------------------
# test_rhc.py compares the decomposed controller with the joint RHC of common/control/centralized.py;
# that comparison means something only if the joint QPs are solved to optimality. Here the
# check is on the QP as handed to piqp (min 1/2 z'Pz + c'z, Az = b, Gz <= h_u, x_l <= z <= x_u),
# with every vector update replayed, and the minimizer piqp returned.


@dataclass
class GenericQP:
    P: np.ndarray
    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h_u: np.ndarray
    x_l: np.ndarray
    x_u: np.ndarray
    z: np.ndarray


@pytest.fixture
def sparse_qps(monkeypatch: pytest.MonkeyPatch) -> list[GenericQP]:
    record: list[GenericQP] = []
    init, solve = qp.SparseQP.__init__, qp._QP.solve

    def spy_init(self, P, c, *, A=None, b=None, G=None, h_u=None, x_l=None, x_u=None, **kwargs):
        init(self, P, c, A=A, b=b, G=G, h_u=h_u, x_l=x_l, x_u=x_u, **kwargs)
        n = P.shape[0]

        def dense(M):
            return np.zeros((0, n)) if M is None else sp.csr_matrix(M).toarray()

        self._kkt = {"P": sp.csr_matrix(P).toarray(), "c": np.array(c, float),
                     "A": dense(A), "b": np.zeros(0) if b is None else np.array(b, float),
                     "G": dense(G), "h_u": np.zeros(0) if h_u is None else np.array(h_u, float),
                     "x_l": np.full(n, -np.inf) if x_l is None else np.array(x_l, float),
                     "x_u": np.full(n, np.inf) if x_u is None else np.array(x_u, float)}

    def spy_solve(self, *, c=None, b=None, h_u=None):
        z = solve(self, c=c, b=b, h_u=h_u)
        data = getattr(self, "_kkt", None)
        if data is not None:  # a SparseQP: keep the vectors as piqp now has them
            for name, value in (("c", c), ("b", b), ("h_u", h_u)):
                if value is not None:
                    data[name] = np.array(value, float)
            record.append(GenericQP(**{k: v.copy() for k, v in data.items()}, z=np.array(z, float)))
        return z

    monkeypatch.setattr(qp.SparseQP, "__init__", spy_init)
    monkeypatch.setattr(qp._QP, "solve", spy_solve)
    return record


def generic_kkt(q: GenericQP) -> dict[str, float]:
    z = q.z
    rows = [q.G]
    gaps = [q.h_u - q.G @ z]
    n = z.size
    fin_u, fin_l = np.isfinite(q.x_u), np.isfinite(q.x_l)
    rows += [np.eye(n)[fin_u], -np.eye(n)[fin_l]]
    gaps += [(q.x_u - z)[fin_u], (z - q.x_l)[fin_l]]
    G, gap = np.vstack(rows), np.concatenate(gaps)
    primal = max(float(np.abs(q.A @ z - q.b).max(initial=0.0)), float(np.max(-gap, initial=0.0)))
    grad = q.P @ z + q.c
    return {"primal": primal, **multipliers(grad, q.A, G, gap, 1.0 + np.abs(G @ z))}


def assert_joint_kkt(record: list[GenericQP]) -> None:
    """Every recorded joint QP meets its KKT conditions, and some have active constraints."""
    active = 0
    for q in record:
        res = generic_kkt(q)
        assert res["primal"] <= 1e-7, res
        assert res["stationarity"] <= STATIONARY and res["complementarity"] <= COMPLEMENTARY, res
        active += res["active"] > 0
    assert active > 0  # constrained optima, not only unconstrained ones


@pytest.mark.parametrize("seed", range(3))
def test_every_qp_of_the_centralized_rhc_satisfies_kkt(seed: int, sparse_qps: list[GenericQP]) -> None:
    sc = random_scenario(seed, n=4, T=8, H=4, constrained="theorem2", recursively_feasible=True)
    simulate(sc, "centralized")
    assert len(sparse_qps) == sc.T - 1  # one joint QP per step with a horizon left
    assert_joint_kkt(sparse_qps)
    # The check can tell: the same point is not optimal for slightly different linear terms.
    q = sparse_qps[0]
    noise = np.random.default_rng(seed).standard_normal(q.c.size)
    moved = GenericQP(**{**q.__dict__, "c": q.c + 1e-4 * np.abs(q.c).max() * noise})
    res = generic_kkt(moved)
    assert max(res["stationarity"], res["complementarity"]) > 1e-6, res


@pytest.mark.parametrize("S", [2, 3])
def test_every_qp_of_the_population_centralized_rhc_satisfies_kkt(
        S: int, sparse_qps: list[GenericQP]) -> None:
    """The oracle of sub-populations (groups with their own A, B, Q, R; deep action rows on the
    sum of the groups' deep actions): the same check on each joint QP it solves."""
    from deepteams.common.model.population_laws import simulate_populations

    sc = load("leader-follower-constrained", overrides={"team.n": 6, "team.T": 8})
    if S == 3:  # a third population and a deep action box that binds (hard rows, not bounds)
        tables = random_tables(np.random.default_rng(5), n=6, T=8, H=4, constrained="theorem3",
                               recursively_feasible=True)
        tables["constraints"]["ubar_min"] = [0.005 * v for v in tables["constraints"]["u_min"]]
        tables["constraints"]["ubar_max"] = [0.005 * v for v in tables["constraints"]["u_max"]]
        tables["populations"] = [{"name": "a", "agents": 2},
                                 {"name": "b", "agents": 2, "A": [[0.5, 0.0], [0.0, 0.8]]},
                                 {"name": "c", "Q": [[2.0, 0.0], [0.0, 1.0]]}]
        tables["rhc"]["bounds"] = "announced"
        sc = from_dict(tables)
    res = simulate_populations(sc, "centralized")
    assert res.max_violation <= 1e-9
    if S == 3:
        ubar = np.einsum("i,tid->td", sc.alpha, res.u[:-1]) / sc.n
        assert np.isclose(np.abs(ubar).max(), sc.constraints.ubar_max.max(), rtol=1e-6)
    assert len(sparse_qps) == sc.T - 1
    assert_joint_kkt(sparse_qps)
