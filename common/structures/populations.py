"""Sub-populations (Section 4A) as a structure: m = S rows, c_i = alpha_i e_s(i).

The aggregate rows are the sub-population deep states xbar_s = (1/n) sum_{i in N_s} alpha_i x_i;
the deep state xbar is their sum. Public parameters: PopulationPublic.to_vector()
(common/model/populations.py). The math lives in common/model/populations.py; this module is its interface.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from deepteams.common.control.qp import QPSettings
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.population_laws import (
    PopulationAgentController,
    simulate_populations,
)
from deepteams.common.model.populations import (
    PopulationPublic,
    population_cost,
    population_public,
    population_violation,
    runtime_model,
)
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.results import Result
from deepteams.common.structures.core import Member, TeamStructure

__all__ = ["PopulationStructure", "PopulationLaw"]



class PopulationLaw:
    def __init__(self, ctrl: PopulationAgentController, pops) -> None:
        self.ctrl, self.pops = ctrl, pops

    @property
    def last_slack(self) -> float:
        return self.ctrl.last_slack

    def act(self, k: int, x: np.ndarray, X: np.ndarray, solution: np.ndarray | None = None) -> np.ndarray:
        if solution is not None:
            raise ProtocolError("a global solution for a team of sub-populations: its agents solve their own")
        return self.ctrl.agent_action(k, x, X)

    def predict(self, k: int, X: np.ndarray) -> np.ndarray:
        """xbar_s <- A_s xbar_s + B_s vbar_s for the populations with a deep state."""
        out = np.zeros_like(X)
        vbar = self.ctrl.last_vbar.reshape(self.ctrl.active.size, -1)
        for slot, s in enumerate(self.ctrl.active):
            p = self.pops[s]
            out[s] = p.A @ X[s] + p.B @ vbar[slot]
        return out


class PopulationStructure(TeamStructure):
    kind = "populations"

    def __init__(self, sc: Scenario) -> None:
        super().__init__(sc)
        self.model = runtime_model(sc)

    @property
    def m(self) -> int:
        return self.model.S

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.model.pops)

    @property
    def public_size(self) -> int:
        return 1 + self.model.S * (3 + self.sc.d_x) + 3

    def member(self, i: int, phase: int = 0) -> Member:
        model = self.model
        s = int(model.of[i])
        c = np.zeros(model.S)
        c[s] = model.alpha[i]
        p = model.pops[s]
        return Member(agent=i, c=c, alpha=float(model.alpha[i]), gamma=float(model.gamma[i]),
                      r=self.sc.r[i], A=p.A, B=p.B, phase=phase)

    def check_member(self, i: int, c: np.ndarray, gamma: float) -> None:
        super().check_member(i, c, gamma)
        s = int(self.model.of[i])
        if np.any(np.delete(c, s) != 0):
            raise ProtocolError(f"agent {i}: loadings outside its population {s} "
                                f"({self.model.pops[s].name}) must be 0")

    def _alpha(self, C: np.ndarray) -> np.ndarray:
        return C[np.arange(C.shape[0]), self.model.of]

    def public(self, C: np.ndarray, gamma: np.ndarray, r: np.ndarray) -> np.ndarray:
        return population_public(self.model, self._alpha(C), gamma, r).to_vector()

    def _public(self, v: np.ndarray, n: int | None = None) -> PopulationPublic:
        return PopulationPublic.from_vector(v, self.sc.n if n is None else n, self.model.S, self.sc.d_x)

    def check_public(self, public: np.ndarray) -> None:
        super().check_public(public)
        self._public(public)

    def describe_public(self, public: np.ndarray) -> dict[str, Any]:
        p = self._public(public)
        return {"mu": p.mu.tolist(), "rbar": p.rbar.tolist(), "kappa_min": p.kappa_min.tolist(),
                "kappa_max": p.kappa_max.tolist(), "pop": [float(v) for v in public]}

    def law(self, public: np.ndarray, member: Member, *, method: str = "decomposed",
            templates: dict | None = None, settings: QPSettings = QPSettings(),
            n: int | None = None) -> PopulationLaw:
        # Own templates: the shared ones of the supervisor are for one model.
        ctrl = PopulationAgentController(self.sc, self.model, self._public(public, n), member.agent,
                                         member.alpha, member.gamma, member.r, settings=settings)
        return PopulationLaw(ctrl, self.model.pops)

    def check_runtime(self, mode: str, method: str) -> None:
        if method != "decomposed":
            raise ConfigError("--method", "[[populations]] have the exact (decomposed) gauge only")
        super().check_runtime(mode, method)

    def simulate(self, method: str = "decomposed", settings: QPSettings = QPSettings()) -> Result:
        return simulate_populations(self.sc, method, settings)

    def cost(self, x: np.ndarray, u: np.ndarray) -> float:
        return population_cost(self.sc, self.model, x, u)

    def violation(self, x: np.ndarray, u: np.ndarray) -> float:
        return population_violation(self.sc, self.model, x, u)

    def deep_series(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("i,tid->td", self.model.alpha, x) / self.sc.n

    def deep_state(self, X: np.ndarray) -> np.ndarray:
        return X.sum(axis=0)
