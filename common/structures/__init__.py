"""The team's structure: one interface for every kind of deep structured team.

A *structure* has m aggregate rows. Agent i carries loadings c_i (m,) and the team's aggregate is
X_t = (1/n) sum_i c_i x_i' (m, d_x): m = 1 for the base model (c_i = alpha_i, X = xbar), S for
sub-populations (c_i = alpha_i e_s(i)), f for multiple features and soft structural constraints
(c_i = F_i, the agent's row of the feature matrix). Everything a process does with the model goes
through this interface, so the agent, the cloud server, the consensus node, the predicted mode,
the in-process simulators and the summary never ask which kind they have:

* agent side: :meth:`TeamStructure.member` (the own loadings, factors, reference and plant, what
  the agent registers; never the others'), :meth:`TeamStructure.law` (its local and global law
  from the public parameters), :meth:`AgentLaw.act` and :meth:`AgentLaw.predict`;
* server side: :meth:`TeamStructure.public` (the public parameters from the registrations, in
  agent order), :meth:`TeamStructure.check_member` (what a registration may claim) and
  :meth:`TeamStructure.aggregate` (X from the contributions c_i x_i');
* consensus: every peer learns the registrations by flooding and calls the same
  :meth:`TeamStructure.public`, so the public parameters are exact;
* whole team: :meth:`TeamStructure.simulate`, :meth:`cost`, :meth:`violation`,
  :meth:`deep_series`.

Adding a kind is one module with a subclass and one line in :data:`KINDS`, plus what the
scenario file says of it: its table in common/model/tables.py and its ``kind`` in common/model/scenario.py.
"""

from __future__ import annotations

from deepteams.common.model.scenario import Scenario
from deepteams.common.structures.base import BaseStructure
from deepteams.common.structures.core import AgentLaw, GlobalSolver, Member, Plant, TeamStructure
from deepteams.common.structures.features import FeatureStructure
from deepteams.common.structures.populations import PopulationStructure

__all__ = ["Member", "AgentLaw", "GlobalSolver", "Plant", "TeamStructure", "KINDS", "structure_of"]

#: every kind of structure, by the name the scenario parser gives it (Scenario.kind)
KINDS: dict[str, type[TeamStructure]] = {
    "base": BaseStructure,
    "populations": PopulationStructure,
    "features": FeatureStructure,
}


def structure_of(sc: Scenario) -> TeamStructure:
    """The structure the scenario file declares (its ``kind``, decided by the scenario parser)."""
    return KINDS[sc.kind](sc)
