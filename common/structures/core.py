"""The interface of a team structure: a member, its law, its plant, the structure itself.

See :mod:`deepteams.common.structures` for what each method is for.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np

from deepteams.common.control.qp import QPSettings
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.noise import agent_noise
from deepteams.common.model.scenario import Scenario
from deepteams.common.wire import Shapes

__all__ = ["Member", "AgentLaw", "GlobalSolver", "TeamStructure", "Plant", "TeamPhase", "team_phases",
           "epoch_at", "present_mask"]


_SUMMED = 1e8  # terms a registration may be summed with: overflow checked with this margin


@dataclass(frozen=True)
class TeamPhase:
    """Steps start..end-1 with one set of factors and one set of agents (the slow time scale).

    ``phase``: the scenario's own attack phase in force (Scenario.phase_index); ``present``: the
    agents of the team, in agent order; ``epoch``: this phase's number, the Params' ``epoch``.
    """

    start: int
    end: int
    epoch: int
    phase: int
    present: tuple[int, ...]


def team_phases(sc: Scenario, losses: Mapping[int, int] | None = None) -> list[TeamPhase]:
    """The run's phases when agent i leaves the team from step ``losses[i]`` (a permanent loss).

    A new phase starts at every step where the scenario's factors change (time-varying attacks)
    and at every step from which an agent is removed; the epoch counts these starts, so epoch e
    is in force from the e-th distinct start on (epoch 0 from step 0). Without losses the phases
    are the scenario's own and the epoch is its attack phase.

    >>> from deepteams.common.model.scenario import load
    >>> sc = load("example1-attacked", overrides={"team.n": 4, "team.T": 30})
    >>> sc.phase_starts
    (0,)
    >>> [(p.start, p.end, p.epoch, p.present) for p in team_phases(sc, {2: 10})]
    [(0, 10, 0, (0, 1, 2, 3)), (10, 30, 1, (0, 1, 3))]
    """
    losses = dict(losses or {})
    starts = sorted(set(sc.phase_starts) | {k for k in losses.values() if 0 < k < sc.T})
    out = []
    for e, (a, b) in enumerate(zip(starts, [*starts[1:], sc.T], strict=True)):
        present = tuple(i for i in range(sc.n) if losses.get(i, sc.T) > a)
        out.append(TeamPhase(start=a, end=b, epoch=e, phase=sc.phase_index(a), present=present))
    return out


def epoch_at(phases: list[TeamPhase], k: int) -> TeamPhase:
    """The phase in force at step k (the first one before step 0)."""
    return max((p for p in phases if p.start <= k), key=lambda p: p.start, default=phases[0])


def present_mask(sc: Scenario, losses: Mapping[int, int] | None) -> np.ndarray:
    """(T, n) bool: agent i is in the team at step t (t < losses[i])."""
    until = np.array([dict(losses or {}).get(i, sc.T) for i in range(sc.n)])
    return np.arange(sc.T)[:, None] < until[None, :]


@dataclass(frozen=True)
class Member:
    """What agent i knows of itself: its loadings, factors, reference, plant and start."""

    agent: int
    c: np.ndarray  # (m,) loadings: the agent's row of the aggregate
    alpha: float  # its influence factor on the deep state xbar
    gamma: float
    r: np.ndarray  # (d_x,)
    A: np.ndarray  # (d_x, d_x) its own plant (its sub-population's)
    B: np.ndarray  # (d_x, d_u)
    phase: int = 0


class Plant:
    """x_{t+1} = A x_t + B u_t + w_t for one agent, with its own noise stream w (T - 1, d_x)."""

    def __init__(self, A: np.ndarray, B: np.ndarray, x0: np.ndarray, w: np.ndarray) -> None:
        self.A, self.B, self.w = A, B, w
        self.x = np.array(x0, dtype=float, copy=True)

    def advance(self, k: int, u: np.ndarray) -> np.ndarray:
        # The simulators' x @ A.T + u @ B.T + w, row by row: the same bits.
        self.x = (self.x[None, :] @ self.A.T + u[None, :] @ self.B.T)[0] + self.w[k]
        return self.x


class AgentLaw(Protocol):
    """Agent i's controller, from its own data and the public parameters only."""

    last_slack: float

    def act(self, k: int, x: np.ndarray, X: np.ndarray, solution: np.ndarray | None = None) -> np.ndarray:
        """u_i (d_u,) at 0-based step k from the own state x (d_x,) and the aggregate X (m, d_x).

        ``solution``: the global problem's solution at step k from the cloud server
        (:meth:`TeamStructure.global_solver`); None: the agent solves it (the paper's form)."""
        ...

    def predict(self, k: int, X: np.ndarray) -> np.ndarray:
        """X_{k+1} (m, d_x) predicted from X_k and the global action of the last :meth:`act`."""
        ...


class GlobalSolver(Protocol):
    """The global problem alone, solved once per step by the cloud server (broadcast mode)."""

    def solution(self, k: int, X: np.ndarray) -> np.ndarray:
        """The solution at step k for the aggregate X (m, d_x), as agents take it in ``act``."""
        ...


class TeamStructure(ABC):
    """The structure of one scenario (built from the file, which every process has)."""

    kind: ClassVar[str] = ""
    #: kinds that can run with --method other than decomposed
    methods: ClassVar[tuple[str, ...]] = ("decomposed",)
    #: kinds whose team can lose an agent mid-run (deepteams run --on-loss continue)
    supports_loss: ClassVar[bool] = False

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc

    # -- sizes
    @property
    @abstractmethod
    def m(self) -> int:
        """The number of aggregate rows."""

    @property
    def n(self) -> int:
        return self.sc.n

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(f"row{j}" for j in range(self.m))

    @property
    def shapes(self) -> Shapes:
        """What the wire checks of this run's messages."""
        return Shapes(self.sc.d_x, self.sc.d_u, self.m)

    # -- agent side
    @abstractmethod
    def member(self, i: int, phase: int = 0) -> Member:
        """Agent i's own registration data for the factors of ``phase``."""

    @abstractmethod
    def law(self, public: np.ndarray, member: Member, *, method: str = "decomposed",
            templates: dict | None = None, settings: QPSettings = QPSettings(),
            n: int | None = None) -> AgentLaw:
        """Agent i's law from the public parameters (a vector of :meth:`public`) of a team of
        ``n`` agents (the Params' n; None: the scenario's, the whole team)."""

    def global_solver(self, public: np.ndarray, member: Member, *, method: str = "decomposed",
                      n: int | None = None) -> GlobalSolver | None:
        """The global problem of the team with these public parameters, for the cloud server to
        solve once per step and broadcast (``member``: any agent of the team, whose law it is
        part of). None: this structure's agents solve their global problems themselves."""
        return None

    def contribution(self, member: Member, x: np.ndarray) -> np.ndarray:
        """c_i x_i' (m, d_x): what agent i contributes to the aggregate."""
        return np.outer(member.c, x)

    # -- server side
    @abstractmethod
    def public(self, C: np.ndarray, gamma: np.ndarray, r: np.ndarray) -> np.ndarray:
        """The public parameters (a vector) from the registered C (n, m), gamma (n,), r (n, d_x)."""

    def check_member(self, i: int, c: np.ndarray, gamma: float) -> None:
        """ProtocolError unless agent i may register loadings c and factor gamma."""
        if c.shape != (self.m,):
            raise ProtocolError(f"agent {i}: registered {c.size} loadings, the scenario has {self.m}")
        if not gamma > 0:
            raise ProtocolError(f"agent {i}: gamma must be > 0")
        with np.errstate(all="ignore"):  # the team's sums of c^2 / gamma and 1 / gamma stay finite
            big = not (np.isfinite(c * c / gamma * _SUMMED).all() and np.isfinite(_SUMMED / gamma))
        if big:
            raise ProtocolError(f"agent {i}: loadings {c.tolist()} and gamma {gamma!r} overflow the "
                                f"team's public parameters")

    def check_public(self, public: np.ndarray) -> None:
        """ProtocolError unless ``public`` fits this structure (agents call it on every Params)."""
        want = self.public_size
        if public.shape != (want,):
            raise ProtocolError(f"public parameters: expected {want} numbers, found {public.size}")
        if not np.isfinite(public).all():
            raise ProtocolError("public parameters: entries must be finite numbers")

    @property
    @abstractmethod
    def public_size(self) -> int:
        """Length of the public-parameter vector."""

    def describe_public(self, public: np.ndarray) -> dict[str, Any]:
        """The public parameters as named JSON values (for summaries and logs)."""
        return {"public": [float(v) for v in public]}

    @staticmethod
    def partial(C: np.ndarray, x: np.ndarray) -> np.ndarray:
        """sum_j c_j x_j' (m, d) over the rows of the loadings C (K, m) and states x (K, d), in
        row order: a batched group's partial aggregate, as the group computes it and the
        cloud server checks it (agents/batch.py)."""
        return (C[:, :, None] * x[:, None, :]).sum(axis=0)

    def aggregate(self, contrib: np.ndarray) -> np.ndarray:
        """X = (1/n) sum_i c_i x_i' from the contributions (n, m, d), summed in agent order."""
        return contrib.sum(axis=0) / contrib.shape[0]

    def deep_state(self, X: np.ndarray) -> np.ndarray:
        """The deep state xbar (d_x,) of the aggregate X (m, d_x), for display and the recorder."""
        return X[0]

    # -- runtime options
    def check_runtime(self, mode: str, method: str) -> None:
        """ConfigError when this structure cannot run in ``mode`` with ``method``."""
        if method not in self.methods:
            raise ConfigError("--method", f"{self.kind} has the {' and '.join(self.methods)} "
                                          f"controller only, found {method!r}")
        if self.sc.constraints is not None and self.sc.rhc.rounds:
            raise ConfigError("rhc.rounds", "coordination rounds run in the in-process simulator only "
                                            "(deepteams solve); use rounds = 0 for a distributed run")
        if mode == "predicted" and len(self.sc.phase_starts) > 1:
            raise ConfigError("--mode", "predicted mode cannot learn factors that change mid-run "
                              "(time-varying attacks): use broadcast or consensus")

    def templates(self, method: str) -> dict:
        """QP templates to build once before forking the agents ({} when there are none)."""
        return {}

    # -- permanent loss of agents (a new phase with the agents present)
    def check_team(self, phase: int, present: tuple[int, ...]) -> None:
        """ConfigError unless the agents ``present`` can go on as a team in attack phase
        ``phase`` (after a permanent loss): the kind must support it, and the smaller team must
        still meet Assumption 1 and the bound construction's guarantee."""
        if len(present) != self.n:
            self._refuse_losses()

    def _refuse_losses(self) -> None:
        raise ConfigError("--on-loss", f"a {self.kind} team cannot lose an agent mid-run (only the "
                                       "base model can): use --on-loss fail")

    def simulate_losses(self, losses: Mapping[int, int], method: str = "decomposed",
                        settings: QPSettings = QPSettings()):
        """The in-process run in which agent i leaves the team from step ``losses[i]``."""
        if losses:
            self._refuse_losses()
        return self.simulate(method, settings)

    def losses_cost(self, x: np.ndarray, u: np.ndarray, losses: Mapping[int, int] | None) -> float:
        """The team cost counting, at each step, the agents present (see :func:`team_phases`)."""
        if losses:
            self._refuse_losses()
        return self.cost(x, u)

    def losses_violation(self, x: np.ndarray, u: np.ndarray, losses: Mapping[int, int] | None) -> float:
        if losses:
            self._refuse_losses()
        return self.violation(x, u)

    def losses_deep_series(self, x: np.ndarray, losses: Mapping[int, int] | None) -> np.ndarray:
        if losses:
            self._refuse_losses()
        return self.deep_series(x)

    # -- the whole team, in one process
    @abstractmethod
    def simulate(self, method: str = "decomposed", settings: QPSettings = QPSettings()):
        """The in-process reference run (``deepteams solve``): a :class:`Result`."""

    @abstractmethod
    def cost(self, x: np.ndarray, u: np.ndarray) -> float:
        """The team cost J_n of trajectories x (T, n, d_x), u (T, n, d_u)."""

    @abstractmethod
    def violation(self, x: np.ndarray, u: np.ndarray) -> float:
        """The largest violation of any constraint (0.0 when all hold)."""

    @abstractmethod
    def deep_series(self, x: np.ndarray) -> np.ndarray:
        """The deep state xbar_t (T, d_x) of trajectories x (T, n, d_x)."""

    # -- helpers shared by the kinds
    def members(self, phase: int = 0) -> list[Member]:
        return [self.member(i, phase) for i in range(self.n)]

    def public_of_members(self, members: list[Member]) -> np.ndarray:
        """:meth:`public` of these members' registrations, in agent order."""
        C = np.array([m.c for m in members]).reshape(len(members), self.m)
        gamma = np.array([m.gamma for m in members])
        r = np.array([m.r for m in members]).reshape(len(members), self.sc.d_x)
        return self.public(C, gamma, r)

    def plant(self, member: Member) -> Plant:
        sc = self.sc
        return Plant(member.A, member.B, sc.x0[member.agent],
                     agent_noise(sc.seed, member.agent, sc.T, sc.d_x, sc.noise_std))
