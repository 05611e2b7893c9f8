"""Multiple features and soft structural constraints (Section 4B) as a structure: m = f rows.

c_i = F_i, agent i's row of the feature matrix (alpha is feature 0); the aggregate rows are the
feature deep states X^j = (1/n) sum_i F_ij x_i. Public parameters: FeaturePublic.to_vector()
(the Gram matrix M = (1/n) sum_i F_i F_i' / gamma_i and (1/n) sum_i F_i r_i'). The math lives in
common/model/features.py and common/model/structural.py; this module is its interface.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from deepteams.common.control.qp import QPSettings
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.features import (
    FeatureAgentController,
    FeaturePublic,
    feature_public,
    simulate_team,
    true_cost,
)
from deepteams.common.model.scenario import Scenario
from deepteams.common.model.structural import runtime_problem, team_problem
from deepteams.common.runtime.results import Result
from deepteams.common.structures.core import Member, TeamStructure

__all__ = ["FeatureStructure", "FeatureLaw"]


class FeatureLaw:
    def __init__(self, ctrl: FeatureAgentController) -> None:
        self.ctrl = ctrl
        self.last_slack = 0.0

    def act(self, k: int, x: np.ndarray, X: np.ndarray, solution: np.ndarray | None = None) -> np.ndarray:
        if solution is not None:
            raise ProtocolError("a global solution for a team with features: its agents solve their own")
        return self.ctrl.agent_action(k, x, X)

    def predict(self, k: int, X: np.ndarray) -> np.ndarray:
        return self.ctrl.predict(k, X)


class FeatureStructure(TeamStructure):
    kind = "features"

    def __init__(self, sc: Scenario) -> None:
        super().__init__(sc)
        self.prob = team_problem(sc)  # refuses constraints, saying why
        self.F = self.prob.features()[0]
        self._labels = tuple(lab for t in self.prob.terms for lab in (t.labels or ("?",) * t.F.shape[1]))

    @property
    def m(self) -> int:
        return int(self.F.shape[1])

    @property
    def labels(self) -> tuple[str, ...]:
        return self._labels

    @property
    def public_size(self) -> int:
        f = self.m
        return 1 + f * f + f * self.sc.d_x

    def member(self, i: int, phase: int = 0) -> Member:
        sc = self.sc
        return Member(agent=i, c=self.F[i].copy(), alpha=float(sc.alpha[i]), gamma=float(sc.gamma[i]),
                      r=sc.r[i], A=sc.A, B=sc.B, phase=phase)

    def public(self, C: np.ndarray, gamma: np.ndarray, r: np.ndarray) -> np.ndarray:
        return feature_public(C, gamma, r).to_vector()

    def _public(self, v: np.ndarray, n: int | None = None) -> FeaturePublic:
        return FeaturePublic.from_vector(v, self.sc.n if n is None else n, self.m, self.sc.d_x)

    def check_public(self, public: np.ndarray) -> None:
        super().check_public(public)
        self._public(public)

    def describe_public(self, public: np.ndarray) -> dict[str, Any]:
        p = self._public(public)
        return {"M": p.M.tolist(), "FR": p.FR.tolist(), "feat": [float(v) for v in public]}

    def law(self, public: np.ndarray, member: Member, *, method: str = "decomposed",
            templates: dict | None = None, settings: QPSettings = QPSettings(),
            n: int | None = None) -> FeatureLaw:
        return FeatureLaw(FeatureAgentController(self.prob, self._public(public, n), member.c, member.gamma,
                                                 member.r))

    def check_runtime(self, mode: str, method: str) -> None:
        if method != "decomposed":
            raise ConfigError("--method", "[features] and [structural] have the decomposed controller only")
        runtime_problem(self.sc)  # refuses factors that change mid-run, saying why
        super().check_runtime(mode, method)

    def simulate(self, method: str = "decomposed", settings: QPSettings = QPSettings()) -> Result:
        return simulate_team(self.prob, method)

    def cost(self, x: np.ndarray, u: np.ndarray) -> float:
        return true_cost(self.prob, x, u)

    def violation(self, x: np.ndarray, u: np.ndarray) -> float:
        return 0.0  # unconstrained only (runtime_problem refuses boxes)

    def deep_series(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("i,tid->td", self.sc.alpha, x) / self.sc.n
