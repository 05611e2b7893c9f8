"""The base model of the paper: one deep state xbar = (1/n) sum_i alpha_i x_i (m = 1).

Public parameters: [mu, alphabar, kappa_max, rbar (d_x)] (common/control/gauge.py, public_quantities),
then with ``rhc.bounds = "tight"`` the deep caps (2 (d_x + d_u), common/control/bounds.py, team_caps).
The in-process simulator is vectorized over the agents where the law is linear; the agents'
laws (common/control/controller.py, AgentController) compute the same numbers row by row, so broadcast
runs reproduce ``deepteams solve`` to the last bit.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from deepteams.common.control.bounds import TIGHT, check_guarantee, team_caps
from deepteams.common.control.centralized import CentralizedRHC, JointLQ
from deepteams.common.control.controller import (
    AgentController,
    GlobalPolicy,
    LocalLQ,
    Public,
    boxes_for,
    local_rhc_factory,
    make_gauge_for,
)
from deepteams.common.control.gauge import deep, public_quantities
from deepteams.common.control.local_team import LocalTeam
from deepteams.common.control.qp import QPSettings
from deepteams.common.control.rhc import HorizonTemplate
from deepteams.common.control.rounds import local_sides, next_boxes
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.cost import max_violation, step_costs, team_cost
from deepteams.common.model.noise import team_noise
from deepteams.common.model.parse import require_psd
from deepteams.common.model.scenario import Phase, Scenario, deep_state_reference_to_standard
from deepteams.common.runtime.results import Result
from deepteams.common.structures.core import Member, TeamStructure, team_phases

__all__ = ["BaseStructure", "BaseLaw", "public_of", "simulate_base", "METHODS", "team_scenario"]

METHODS = ("decomposed", "paper", "centralized")


def public_of(sc: Scenario) -> Public:
    """The public parameters of the scenario's own factors (what the server would compute)."""
    mu, alpha_bar, r_bar, kappa_max = public_quantities(sc.alpha, sc.gamma, sc.r)
    return Public(n=sc.n, mu=mu, alpha_bar=alpha_bar, r_bar=r_bar, kappa_max=kappa_max,
                  caps=team_caps(sc, sc.alpha, sc.gamma))


def team_scenario(scp: Scenario, present: tuple[int, ...]) -> Scenario:
    """The scenario of one phase (``scp = sc.for_phase(p)``) for the agents ``present`` alone.

    A permanent loss makes a new phase on the slow time scale, as a time-varying attack does:
    n is the number of agents present, and what depends on the team is recomputed from their
    factors: mu, alphabar, rbar and kappa_max (from the registrations, by whoever computes the
    public parameters), Example 1's standard-form Qbar (gammabar changes with the team,
    deep_state_reference_to_standard), Assumption 1 and the bound construction's guarantee
    (Theorems 2/3 or the announced split: ConfigError when the smaller team has none).
    The whole team gives ``scp`` itself.
    """
    if len(present) == scp.n:
        return scp
    if not present:
        raise ConfigError("--on-loss", "every agent is lost: no team is left")
    idx = np.array(present, dtype=int)
    alpha, gamma = scp.alpha[idx], scp.gamma[idx]
    Qbar = scp.Qbar
    if scp.local_reference == "deep_state":
        Qbar_in = scp.Qbar if scp.Qbar_input is None else scp.Qbar_input
        Qbar = deep_state_reference_to_standard(scp.Q, Qbar_in, alpha, gamma)
    mu = float(np.mean(alpha**2 / gamma))
    what = f"without agent(s) {sorted(set(range(scp.n)) - set(present))}"
    if mu <= 0:
        raise ConfigError("--on-loss", f"the agents left have no deep state ({what}: all factors zero)")
    require_psd(scp.Q / mu + Qbar, "--on-loss", definite=False, what=f" as Q/mu + Qbar {what}")
    require_psd(scp.R / mu + scp.Rbar, "--on-loss", definite=True, what=f" as R/mu + Rbar {what}")
    team = scp.replace(n=int(idx.size), alpha=alpha, gamma=gamma, x0=scp.x0[idx], r=scp.r[idx], Qbar=Qbar,
                       phases=(Phase(start=0, alpha=alpha, gamma=gamma, Qbar=Qbar),))
    if team.constraints is not None:
        try:
            check_guarantee(team, method="decomposed")
        except ConfigError as exc:
            raise ConfigError("--on-loss", f"{what}: {exc}") from exc
    return team


def _window(team: Scenario, sc: Scenario, a: int, b: int) -> Scenario:
    """``team`` (one phase) over steps a..b-1 of ``sc``: for per-step costs and violations."""
    return team.replace(T=b - a, s=sc.s[a:b], qbar=sc.qbar[a:b])


class BaseLaw:
    """:class:`AgentController` on the aggregate X = [xbar] (1, d_x)."""

    def __init__(self, ctrl: AgentController, A: np.ndarray, B: np.ndarray) -> None:
        self.ctrl, self.A, self.B = ctrl, A, B

    @property
    def last_slack(self) -> float:
        return self.ctrl.last_slack

    def act(self, k: int, x: np.ndarray, X: np.ndarray, solution: np.ndarray | None = None) -> np.ndarray:
        return self.ctrl.agent_action(k, x, X[0], solution)

    def predict(self, k: int, X: np.ndarray) -> np.ndarray:
        # Section 3C, fully decentralized: the deep action is the own global action.
        return (self.A @ X[0] + self.B @ self.ctrl.last_global)[None, :]


class BaseGlobal:
    """The global problem of :class:`AgentController` alone (the cloud server's copy)."""

    def __init__(self, glob: GlobalPolicy) -> None:
        self.glob = glob

    def solution(self, k: int, X: np.ndarray) -> np.ndarray:
        return self.glob.solution(k, self.glob.global_action(k, X[0]))


class BaseStructure(TeamStructure):
    """m = 1: c_i = alpha_i, X = xbar."""

    kind = "base"
    methods = ("decomposed", "paper")
    supports_loss = True

    @property
    def m(self) -> int:
        return 1

    @property
    def labels(self) -> tuple[str, ...]:
        return ("alpha",)

    @property
    def _caps_size(self) -> int:
        """Length of the tight split's caps in the public vector (0 for other constructions)."""
        sc = self.sc
        return 2 * (sc.d_x + sc.d_u) if sc.constraints is not None and sc.rhc.bounds == TIGHT else 0

    @property
    def public_size(self) -> int:
        return 3 + self.sc.d_x + self._caps_size

    def member(self, i: int, phase: int = 0) -> Member:
        scp = self.sc.for_phase(phase)
        alpha = float(scp.alpha[i])
        return Member(agent=i, c=np.array([alpha]), alpha=alpha, gamma=float(scp.gamma[i]),
                      r=self.sc.r[i], A=self.sc.A, B=self.sc.B, phase=phase)

    def public(self, C: np.ndarray, gamma: np.ndarray, r: np.ndarray) -> np.ndarray:
        mu, alpha_bar, r_bar, kappa_max = public_quantities(C[:, 0], gamma, r)
        caps = team_caps(self.sc, C[:, 0], gamma)
        return np.concatenate([[mu, alpha_bar, kappa_max], r_bar, *([] if caps is None else [caps])])

    def _public(self, v: np.ndarray, n: int | None = None) -> Public:
        d_x = self.sc.d_x
        caps = np.array(v[3 + d_x:]) if self._caps_size else None
        return Public(n=self.sc.n if n is None else n, mu=float(v[0]), alpha_bar=float(v[1]),
                      r_bar=np.array(v[3:3 + d_x]), kappa_max=float(v[2]), caps=caps)

    def check_public(self, public: np.ndarray) -> None:
        super().check_public(public)
        if not public[0] > 0:
            raise ProtocolError(f"public parameters: mu must be > 0, found {public[0]:g}")

    def describe_public(self, public: np.ndarray) -> dict[str, Any]:
        p = self._public(public)
        return {"mu": p.mu, "alpha_bar": p.alpha_bar, "r_bar": p.r_bar.tolist(), "kappa_max": p.kappa_max}

    def law(self, public: np.ndarray, member: Member, *, method: str = "decomposed",
            templates: dict | None = None, settings: QPSettings = QPSettings(),
            n: int | None = None) -> BaseLaw:
        scp = self.sc.for_phase(member.phase)
        p = self._public(public, n)
        if p.n != self.sc.n and scp.local_reference == "deep_state":
            # A smaller team (a permanent loss): Example 1's standard-form Qbar has gammabar in
            # it, gammabar = k alphabar with the agent's own k = gamma_i / alpha_i (the form
            # needs gamma proportional to alpha), as team_scenario computes it from all factors.
            k = member.gamma / member.alpha
            Qbar_in = scp.Qbar if scp.Qbar_input is None else scp.Qbar_input
            scp = scp.replace(Qbar=Qbar_in + (k * p.alpha_bar - 2.0 * k) * scp.Q)
        ctrl = AgentController(scp, p, method, member.alpha, member.gamma, member.r,
                               agent=member.agent, templates=templates, settings=settings)
        return BaseLaw(ctrl, member.A, member.B)

    def global_solver(self, public: np.ndarray, member: Member, *, method: str = "decomposed",
                      n: int | None = None) -> BaseGlobal:
        # The global problem is the same in every agent's law (it depends on the public
        # parameters only): the server's copy is that of any member.
        return BaseGlobal(self.law(public, member, method=method, n=n).ctrl.glob)

    def check_team(self, phase: int, present: tuple[int, ...]) -> None:
        team_scenario(self.sc.for_phase(phase), present)

    def simulate_losses(self, losses: Mapping[int, int], method: str = "decomposed",
                        settings: QPSettings = QPSettings()) -> Result:
        return simulate_base(self.sc, method, settings, losses=losses)

    def losses_cost(self, x: np.ndarray, u: np.ndarray, losses: Mapping[int, int] | None) -> float:
        if not losses:
            return self.cost(x, u)
        total = 0.0
        for ph in team_phases(self.sc, losses):
            a, b, idx = ph.start, ph.end, list(ph.present)
            team = _window(team_scenario(self.sc.for_phase(ph.phase), ph.present), self.sc, a, b)
            total += float(step_costs(team, x[a:b][:, idx], u[a:b][:, idx]).sum())
        return total

    def losses_violation(self, x: np.ndarray, u: np.ndarray, losses: Mapping[int, int] | None) -> float:
        if not losses:
            return self.violation(x, u)
        c = self.sc.constraints
        if c is None:
            return 0.0
        worst = 0.0
        for ph in team_phases(self.sc, losses):
            idx = list(ph.present)
            alpha = team_scenario(self.sc.for_phase(ph.phase), ph.present).alpha
            xs = x[ph.start:ph.end][:, idx]
            us = u[ph.start:min(ph.end, self.sc.T - 1)][:, idx]  # u_T = 0 is no decision
            for v, lo, hi in ((xs, c.x_min, c.x_max), (us, c.u_min, c.u_max),
                              (np.einsum("i,tid->td", alpha, xs) / len(idx), c.xbar_min, c.xbar_max),
                              (np.einsum("i,tid->td", alpha, us) / len(idx), c.ubar_min, c.ubar_max)):
                worst = max(worst, float(np.max(v - hi, initial=0.0)), float(np.max(lo - v, initial=0.0)))
        return worst

    def losses_deep_series(self, x: np.ndarray, losses: Mapping[int, int] | None) -> np.ndarray:
        if not losses:
            return self.deep_series(x)
        out = np.empty((self.sc.T, self.sc.d_x))
        for ph in team_phases(self.sc, losses):
            alpha = team_scenario(self.sc.for_phase(ph.phase), ph.present).alpha
            idx = list(ph.present)
            for k in range(ph.start, ph.end):
                out[k] = deep(x[k, idx], alpha)
        return out

    def check_runtime(self, mode: str, method: str) -> None:
        super().check_runtime(mode, method)

    def templates(self, method: str) -> dict:
        """The local QP matrices of every horizon length, shared by all agents (built before fork)."""
        sc = self.sc
        if sc.constraints is None:
            return {}
        if method != "decomposed":
            check_guarantee(sc, method=method)
        public = public_of(sc)
        boxes = boxes_for(sc, make_gauge_for(public, method), public)
        return {h: HorizonTemplate.build(sc.A, sc.B, sc.Q, sc.R, h, boxes.local_u, boxes.local_x,
                                         sc.rhc.penalty)
                for h in range(1, min(sc.rhc.H, sc.T - 1) + 1)}

    def simulate(self, method: str = "decomposed", settings: QPSettings = QPSettings()) -> Result:
        return simulate_base(self.sc, method, settings)

    def cost(self, x: np.ndarray, u: np.ndarray) -> float:
        return team_cost(self.sc, x, u)

    def violation(self, x: np.ndarray, u: np.ndarray) -> float:
        return max_violation(self.sc, x, u)

    def deep_series(self, x: np.ndarray) -> np.ndarray:
        return np.stack([deep(x[k], scp.alpha) for a, b, scp in self.sc.segments() for k in range(a, b)])


def _step(sc: Scenario, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    return x @ sc.A.T + u @ sc.B.T + w


def simulate_base(sc: Scenario, method: str = "decomposed", settings: QPSettings = QPSettings(),
                  vectorized: bool = True, losses: Mapping[int, int] | None = None) -> Result:
    """Run the base model with all agents in this process.

    ``vectorized``: the local RHC problems of all agents at once (LocalTeam: every unconstrained
    minimizer in one pass, piqp only where a bound binds); False: one LocalRHC.local_action per agent,
    as the agent processes do. Both give the same numbers to the last bit.

    When attacks change the factors mid-run, every phase starts from the state reached, with
    the public parameters, bounds and controllers recomputed for the new factors (the
    two-time-scale view of Section 5's Remark): what the runtime does on re-registration.

    ``losses``: agent i leaves the team from step ``losses[i]`` (a permanent loss, ``deepteams
    run --on-loss continue``): from there the phase is that of the agents present alone
    (:func:`team_scenario`); a lost agent's states from its last step on are NaN, its actions 0.
    """
    if method not in METHODS:
        raise ConfigError("method", f"expected one of {', '.join(METHODS)}, found {method!r}")
    t0 = time.perf_counter()
    n, T = sc.n, sc.T
    x = np.empty((T, n, sc.d_x))
    u = np.zeros((T, n, sc.d_u))
    xbar = np.empty((T, sc.d_x))
    w = team_noise(sc.seed, n, T, sc.d_x, sc.noise_std)
    x[0] = sc.x0
    max_slack = 0.0
    if not losses:
        for a, b, scp in sc.segments():
            max_slack = max(max_slack, _run_phase(scp, method, settings, a, b, x, u, xbar, w, vectorized))
        return Result(
            method=method, x=x, u=u, xbar=xbar, cost=team_cost(sc, x, u),
            max_violation=max_violation(sc, x, u), wall_s=time.perf_counter() - t0, max_slack=max_slack,
        )
    for ph in team_phases(sc, losses):
        idx = list(ph.present)
        team = team_scenario(sc.for_phase(ph.phase), ph.present)
        xs, us = x[:, idx], u[:, idx]  # the agents present, in agent order
        max_slack = max(max_slack, _run_phase(team, method, settings, ph.start, ph.end, xs, us, xbar,
                                              w[:, idx], vectorized))
        x[:, idx], u[:, idx] = xs, us
    for i, k in losses.items():  # not in the team from step k on
        x[k:, i] = np.nan
        u[k:, i] = 0.0
    st = BaseStructure(sc)
    return Result(
        method=method, x=x, u=u, xbar=xbar, cost=st.losses_cost(x, u, losses),
        max_violation=st.losses_violation(x, u, losses), wall_s=time.perf_counter() - t0,
        max_slack=max_slack, extra={"losses": {str(i): int(k) for i, k in losses.items()}},
    )


def _run_phase(sc: Scenario, method: str, settings: QPSettings, first: int, end: int,
               x: np.ndarray, u: np.ndarray, xbar: np.ndarray, w: np.ndarray,
               vectorized: bool = True) -> float:
    """Steps first..end-1 with this phase's factors; fills x, u, xbar in place."""
    n, T = sc.n, sc.T
    max_slack = 0.0
    if method == "centralized":
        ctrl = JointLQ(sc) if sc.constraints is None else CentralizedRHC(sc)
        for k in range(first, end):
            xbar[k] = deep(x[k], sc.alpha)
            u[k] = ctrl.team_action(k, x[k])
            max_slack = max(max_slack, getattr(ctrl, "last_slack", 0.0))
            if k < T - 1:
                x[k + 1] = _step(sc, x[k], u[k], w[k])
        return max_slack
    public = public_of(sc)
    gauge = make_gauge_for(public, method)
    if sc.constraints is not None and method != "decomposed":
        check_guarantee(sc, method=method)  # decomposed was checked at load
    boxes = boxes_for(sc, gauge, public)
    glob = GlobalPolicy(sc, gauge, boxes, settings)
    kappa = gauge.kappa(sc.alpha, sc.gamma)
    dr = sc.r - kappa[:, None] * public.r_bar[None, :]
    team: LocalTeam | None = None
    locals_ = None
    if boxes is None:
        local = LocalLQ(sc)
    elif vectorized:
        team = LocalTeam(sc, boxes, kappa, settings, price_weights=sc.alpha / sc.gamma)
    else:
        make = local_rhc_factory(sc, boxes, settings, kappa=kappa, price_weights=sc.alpha / sc.gamma)
        locals_ = [make(i) for i in range(n)]
    own = None
    if boxes is not None and boxes.announced:
        own = boxes.own_u.of(kappa)  # every agent's own action box (elementwise: LocalRHC's)
    rounds = sc.rhc.rounds if own is not None else 0
    if rounds and team is None:
        raise ConfigError("rhc.rounds", "coordination rounds run in the vectorized simulator only")
    if team is not None:
        team.keep_plans = rounds > 0
    for k in range(first, end):
        xbar[k] = deep(x[k], sc.alpha)
        vbar = glob.global_action(k, xbar[k])
        dx = x[k] - kappa[:, None] * xbar[k][None, :]
        plan = glob.plan if own is not None else None
        price = glob.price(k, xbar[k]) if boxes is not None and boxes.priced else None
        box_u = own
        if team is not None:
            dv = team.local_action(k, dx, dr, plan, price=price)
            max_slack = max(max_slack, team.last_slack)
            if rounds and plan is not None and team.last_V is not None:
                dv, box_u, slack = _coordinate(sc, team, k, dx, dr, plan, kappa, gauge.deep_gain, rounds,
                                               price)
                max_slack = max(max_slack, slack)
        elif locals_ is not None:
            dv = np.stack([loc.local_action(k, dx[i], dr[i], plan, price=price)
                           for i, loc in enumerate(locals_)])
            max_slack = max(max_slack, max(loc.last_slack for loc in locals_))
        else:
            dv = local.local_action(k, dx, dr)
        max_slack = max(max_slack, glob.last_slack)
        u[k] = dv + kappa[:, None] * vbar[None, :]
        if box_u is not None:  # LocalRHC.project, for all agents at once (same arithmetic)
            u[k] = np.minimum(np.maximum(u[k], box_u[0]), box_u[1])
        if k < T - 1:
            x[k + 1] = _step(sc, x[k], u[k], w[k])
    return max_slack


def _coordinate(sc: Scenario, team: LocalTeam, k: int, dx: np.ndarray, dr: np.ndarray,
                plan: tuple[np.ndarray, np.ndarray], kappa: np.ndarray, deep_gain: float,
                rounds: int, price: np.ndarray | None = None
                ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], float]:
    """``rounds`` coordination rounds of step k after the first local solves (common/control/rounds.py):
    (dv (n, d_u), every agent's action box of step k (n, d_u) x 2, the largest slack)."""
    c = sc.constraints
    assert c is not None and team.last_V is not None and team.last_Y is not None
    h = team.rhc.horizon(k)
    vplan, yplan = plan[0].reshape(-1), plan[1].reshape(-1)
    tile = [np.tile(side, h) for side in (c.u_min, c.u_max, c.ubar_min, c.ubar_max,
                                          c.x_min, c.x_max, c.xbar_min, c.xbar_max)]
    slack = 0.0
    dv = np.empty(0)
    bv: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
    for _ in range(rounds):
        Zv = team.last_V + kappa[:, None] * vplan[None, :]
        Zy = team.last_Y + kappa[:, None] * yplan[None, :]
        bv = next_boxes(sc.alpha, kappa, Zv, *tile[:4], deep_gain)
        by = next_boxes(sc.alpha, kappa, Zy, *tile[4:], deep_gain)
        sv, sy = local_sides(kappa, bv, vplan, False), local_sides(kappa, by, yplan, True)
        dv = team.local_action(k, dx, dr, plan, (sv[0], sv[1], sy[0], sy[1]), price)
        slack = max(slack, team.last_slack)
    d_u = sc.d_u
    return dv, (bv[0][:, :d_u], bv[1][:, :d_u]), slack
