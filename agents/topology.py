"""The consensus graph of a run from its command-line options, one way for ``run``, ``broker``,
``agent`` and ``study``: every host builds the same graph, and a graph that cannot be built is
the ConfigError of its flag, in the command line's words."""

from __future__ import annotations

from typing import TYPE_CHECKING

from deepteams.common.errors import ConfigError, GraphError
from deepteams.common.model.scenario import Scenario

if TYPE_CHECKING:
    from deepteams.consensus.protocol import ConsensusConfig, Topology

__all__ = ["run_topology", "topology_hint"]


_TOPOLOGY_FLAGS = {"radius=...": "--radius R", "k=...": "--knn K", "p=...": "--p P",
                   "edges=...": "--edges FILE"}


def topology_hint(message: str) -> str:
    """A graph's error in the command line's words: "needs radius=...; pass it to build()" ->
    "needs --radius R"."""
    for param, flag in _TOPOLOGY_FLAGS.items():
        if f"needs {param}" in message:
            return message.split(f"needs {param}")[0] + f"needs {flag}"
    return message


def run_topology(cfg: ConsensusConfig, sc: Scenario) -> Topology:
    """The consensus graph of a run (``run``, ``broker``, ``agent``: every host builds the same)
    on the scenario's initial positions; ConfigError naming --topology in the command line's
    words if a parameter is missing or the graph does not connect the team (``broker`` and
    ``agent`` said "needs radius=...; pass it to build()" and exited 1)."""
    from deepteams.consensus.protocol import build_topology

    try:
        return build_topology(cfg, sc.n, sc.x0, seed=sc.seed)
    except GraphError as exc:
        raise ConfigError("--topology", topology_hint(str(exc))) from None
