"""The two-time-scale consensus of Section 3C as a configuration and an in-process estimator.

Between two control steps every agent runs K synchronous rounds with its neighbours, starting
from its contribution alpha_i x_i; the average of the contributions is the deep state, so after K
rounds agent i holds an estimate of xbar (exact as K grows). :class:`ConsensusEstimator` computes
the same rounds in matrix form (W^K z_0, or Chebyshev), which is what the distributed protocol
computes node by node (consensus/node.py); the tests check the two agree to 1e-12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepteams.common.errors import ConfigError
from deepteams.common.model import graphs
from deepteams.consensus import analysis, iterate, weights

__all__ = ["ConsensusConfig", "Topology", "build_topology", "ConsensusEstimator", "fingerprint"]


@dataclass(frozen=True)
class ConsensusConfig:
    """Options of ``--mode consensus``: the graph, the weights, the rounds per step."""

    topology: str = "ring"
    weights: str = "metropolis"
    accel: str | None = None
    rounds: int | None = None  # K; or chosen from tol
    tol: float | None = None
    max_rounds: int = 10_000
    radius: float | None = None  # geometric
    k: int | None = None  # knn
    p: float | None = None  # erdos-renyi
    edges: str | None = None  # edge-list file
    registration_tol: float = 1e-14  # unused: registration floods the exact registrations
    round_timeout: float = 5.0

    def __post_init__(self) -> None:
        if self.accel not in iterate.ACCELERATIONS:
            raise ConfigError("--accel", f"expected chebyshev or nothing, found {self.accel!r}")
        if self.rounds is None and self.tol is None:
            raise ConfigError("--rounds", "give --rounds K, or --tol EPS (with --max-rounds K)")
        if self.rounds is not None and self.rounds < 1:
            raise ConfigError("--rounds", f"expected an integer >= 1, found {self.rounds}")
        if self.tol is not None and not 0 < self.tol < 1:
            raise ConfigError("--tol", f"expected a tolerance in (0, 1), found {self.tol}")


@dataclass(frozen=True)
class Topology:
    """Graph, weights and the derived numbers every agent computes identically."""

    adj: np.ndarray  # (n, n) bool
    W: np.ndarray  # (n, n) doubly stochastic
    rho: float  # SLEM of W
    rounds: int  # K per control step
    registration_rounds: int
    diameter: int

    def neighbors(self, i: int) -> list[int]:
        return graphs.neighbors(self.adj, i)

    def edges(self) -> list[tuple[int, int]]:
        i, j = np.nonzero(np.triu(self.adj, 1))
        return list(zip(i.tolist(), j.tolist(), strict=True))


def _diameter(adj: np.ndarray) -> int:
    n = adj.shape[0]
    reach = np.eye(n, dtype=bool)
    d = 0
    while not reach.all():
        reach = reach | (reach.astype(int) @ adj.astype(int) > 0)
        d += 1
    return d


def build_topology(cfg: ConsensusConfig, n: int, positions: np.ndarray, seed: int = 0) -> Topology:
    """Graph of ``cfg`` on the agents' initial positions; rejects disconnected graphs."""
    adj = graphs.build(cfg.topology, n, positions, radius=cfg.radius, k=cfg.k, p=cfg.p,
                       seed=seed, edges=cfg.edges)
    W = weights.design(cfg.weights, adj)
    rho = analysis.slem(W)
    if cfg.rounds is not None:
        K = cfg.rounds
    else:
        K = min(analysis.predicted_rounds(W, cfg.tol, cfg.accel), cfg.max_rounds)
        K = max(K, 1)
    # Registration floods every agent's registration along the graph: exact after the diameter.
    diameter = _diameter(adj)
    return Topology(adj=adj, W=W, rho=rho, rounds=K, registration_rounds=max(diameter, 1),
                    diameter=diameter)


def fingerprint(topo: Topology, accel: str | None) -> str:
    """What fixes a consensus run's numbers (the graph, its weights, K, the acceleration), in 16
    hex digits: every peer of a run across hosts puts it in its result and the broker compares
    it with its own (hosts given other options than the broker's)."""
    import hashlib

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(topo.adj, dtype=bool).tobytes())
    h.update(np.ascontiguousarray(topo.W, dtype=float).tobytes())
    h.update(f"{topo.adj.shape[0]}|{topo.rounds}|{topo.registration_rounds}|{accel or 'none'}".encode())
    return h.hexdigest()[:16]


class ConsensusEstimator:
    """K rounds of consensus per step in matrix form: per-agent estimates of the deep state."""

    def __init__(self, topo: Topology, accel: str | None) -> None:
        self.topo = topo
        self.accel = accel

    def estimate(self, k: int, contributions: np.ndarray) -> np.ndarray:
        W, K = self.topo.W, self.topo.rounds
        if self.accel == "chebyshev":
            return iterate.chebyshev(W, contributions, K, self.topo.rho)
        return iterate.plain(W, contributions, K)
