"""The tables of Section 4, parsed at load into typed, frozen records.

``[[populations]]``, ``[features]`` and ``[structural]`` are checked here, when the scenario is
loaded: an unknown or misspelt key, a wrong type or shape is a :class:`ConfigError` naming the
field (``features.cohesive.wieght``), so ``deepteams`` exits with code 2 before anything runs.
The model modules (common/model/populations.py, features.py, structural.py) build their math
from these records only.

>>> t = parse_tables({"features": {"k": 2, "cohesive": {"graph": "ring", "weight": 2.0}}}, 4, 3, 2, 2)
>>> t.features.k, t.features.cohesive.weight, t.features.cohesive.graph
(2, 2.0, 'ring')
>>> parse_tables({"features": {"cohesive": {"graph": "ring", "wieght": 2.0}}}, 4, 3, 2, 2)
... # doctest: +ELLIPSIS
Traceback (most recent call last):
...
deepteams.common.errors.ConfigError: features.cohesive.wieght: unknown key; allowed keys here: ...
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from deepteams.common.errors import ConfigError, DimensionError
from deepteams.common.model.parse import boolean, check_keys, matrix, number, require_psd, string, symmetric

__all__ = ["GRAPHS", "OPERATORS", "Graph", "PopulationTable", "FeatureSet", "Cohesive", "FeaturesTable",
           "SoftConstraint", "StructuralTable", "Tables", "parse_tables", "TABLE_KEYS"]

GRAPHS = ("ring", "complete", "path", "star")
OPERATORS = ("adjacency", "laplacian")
TABLE_KEYS = ("populations", "features", "structural")

#: a graph name of GRAPHS, or edges (i, j, weight)
Graph = str | tuple[tuple[int, int, float], ...]


@dataclass(frozen=True)
class PopulationTable:
    """One ``[[populations]]`` table; None where the file leaves the scenario's value."""

    name: str
    agents: tuple[int, ...] | int | None  # ids, a count of the lowest free ids, or the rest
    A: np.ndarray | None
    B: np.ndarray | None
    Q: np.ndarray | None
    R: np.ndarray | None
    alpha: float | tuple[float, ...] | None  # one value, or one per member
    gamma: float | tuple[float, ...] | str | None  # ... or "alpha"


@dataclass(frozen=True)
class FeatureSet:
    """An extra set of influence factors with cost |X - s_t|_Qbar + |U|_Rbar."""

    name: str
    alpha: np.ndarray  # (n,)
    Qbar: np.ndarray
    Rbar: np.ndarray
    s: np.ndarray  # (T, d_x)


@dataclass(frozen=True)
class Cohesive:
    """(w/n) x' (L (x) W) x of eq. (general_cost_cohesive)."""

    graph: Graph
    weight: float
    W: np.ndarray


@dataclass(frozen=True)
class FeaturesTable:
    sets: tuple[FeatureSet, ...]
    cohesive: Cohesive | None
    k: int | None  # dominant cohesive features kept; None: all


@dataclass(frozen=True)
class SoftConstraint:
    """``[structural.actions]`` or ``[structural.dynamics]``: (w/n) sum gamma_i |e_i|^2."""

    side: str  # "actions" or "dynamics"
    graph: Graph
    directed: bool
    operator: str
    gain: float
    weight: float
    K: np.ndarray  # (m, d_x)
    M0: np.ndarray  # H0 (d_u, d_x) for actions, S0 (d_x, d_x) for dynamics


@dataclass(frozen=True)
class StructuralTable:
    actions: SoftConstraint | None
    dynamics: SoftConstraint | None
    k: int | None


@dataclass(frozen=True)
class Tables:
    populations: tuple[PopulationTable, ...] = ()
    features: FeaturesTable | None = None
    structural: StructuralTable | None = None

    @property
    def kind(self) -> str:
        """The team structure these tables declare (deepteams.common.structures.KINDS)."""
        if self.populations:
            return "populations"
        if self.features is not None or self.structural is not None:
            return "features"
        return "base"


def _graph(spec: Any, where: str, n: int) -> Graph:
    if isinstance(spec, str):
        if spec not in GRAPHS:
            raise ConfigError(where, f"expected one of {', '.join(GRAPHS)} or an edge list, found {spec!r}")
        return spec
    if not isinstance(spec, list):
        raise ConfigError(where, "expected a graph name or an edge list [[i, j], ...]")
    edges = []
    for e, item in enumerate(spec):
        ok = isinstance(item, list) and len(item) in (2, 3) and all(
            isinstance(v, int) and not isinstance(v, bool) and 0 <= v < n for v in item[:2])
        if not ok or (len(item) == 3 and (isinstance(item[2], bool) or not isinstance(item[2], int | float))):
            raise ConfigError(f"{where}[{e}]", f"expected [i, j] or [i, j, weight], ids in 0..{n - 1}")
        if item[0] == item[1]:
            raise ConfigError(f"{where}[{e}]", "self-loops are not edges")
        if len(item) == 3 and not math.isfinite(item[2]):
            raise ConfigError(f"{where}[{e}]", f"the weight must be a finite number, found {item[2]!r}")
        edges.append((item[0], item[1], float(item[2]) if len(item) == 3 else 1.0))
    return tuple(edges)


def _rank(value: Any, where: str) -> int | None:
    """``k``: a count of dominant features, or ``"all"`` (None: all)."""
    if value is None or value == "all":
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(where, f'expected an integer >= 0 or "all", found {value!r}')
    return value


def _factors(value: Any, where: str, allow_alpha: bool) -> float | tuple[float, ...] | str:
    if isinstance(value, str):
        if value == "alpha" and allow_alpha:
            return value
        raise ConfigError(where, 'expected a number, a list of one number per member'
                          + (', or "alpha"' if allow_alpha else ""))
    if isinstance(value, list):
        return tuple(number(v, f"{where}[{j}]") for j, v in enumerate(value))
    return number(value, where)


def _populations(items: Any, n: int, d_x: int, d_u: int) -> tuple[PopulationTable, ...]:
    if not isinstance(items, list) or not items:
        raise ConfigError("populations", "expected a non-empty array of tables [[populations]]")
    out = []
    keys = {"name", "agents", "A", "B", "Q", "R", "alpha", "gamma"}
    for k, raw in enumerate(items):
        where = f"populations[{k}]"
        raw = check_keys(raw, keys, where)
        agents = raw.get("agents")
        if isinstance(agents, list):
            if not agents or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n
                                     for i in agents):
                raise ConfigError(f"{where}.agents", f"expected a non-empty list of ids 0..{n - 1}")
            agents = tuple(agents)
        elif agents is not None and (isinstance(agents, bool) or not isinstance(agents, int) or agents < 1):
            raise ConfigError(f"{where}.agents", "expected a list of agent ids or a count >= 1")

        def mat(key: str, shape: tuple[int, int], raw: dict = raw, where: str = where) -> np.ndarray | None:
            return matrix(raw[key], f"{where}.{key}", shape) if key in raw else None

        Q, R = mat("Q", (d_x, d_x)), mat("R", (d_u, d_u))
        if Q is not None:
            Q = symmetric(Q, f"{where}.Q")
            require_psd(Q, f"{where}.Q", definite=False)
        if R is not None:
            R = symmetric(R, f"{where}.R")
            require_psd(R, f"{where}.R", definite=True)
        out.append(PopulationTable(
            name=string(raw.get("name", f"population{k}"), f"{where}.name"), agents=agents,
            A=mat("A", (d_x, d_x)), B=mat("B", (d_x, d_u)), Q=Q, R=R,
            alpha=_factors(raw["alpha"], f"{where}.alpha", False) if "alpha" in raw else None,  # type: ignore[arg-type]
            gamma=_factors(raw["gamma"], f"{where}.gamma", True) if "gamma" in raw else None))
    return tuple(out)


def _features(raw: Any, n: int, T: int, d_x: int, d_u: int) -> FeaturesTable:
    raw = check_keys(raw, {"sets", "cohesive", "k"}, "features")
    sets = []
    items = raw.get("sets", [])
    if not isinstance(items, list):
        raise ConfigError("features.sets", "expected an array of tables [[features.sets]]")
    for j, item in enumerate(items):
        where = f"features.sets[{j}]"
        item = check_keys(item, {"name", "alpha", "Qbar", "Rbar", "s"}, where)
        if "alpha" not in item:
            raise ConfigError(f"{where}.alpha", "required: one factor per agent")
        try:
            alpha = np.broadcast_to(np.array(item["alpha"], dtype=float), (n,)).copy()
        except (TypeError, ValueError) as exc:
            raise DimensionError(f"{where}.alpha", (n,), np.shape(item["alpha"])) from exc
        if not np.isfinite(alpha).all():
            raise ConfigError(f"{where}.alpha", "entries must be finite numbers")
        Qbar = matrix(item.get("Qbar", np.zeros((d_x, d_x))), f"{where}.Qbar", (d_x, d_x))
        Rbar = matrix(item.get("Rbar", np.zeros((d_u, d_u))), f"{where}.Rbar", (d_u, d_u))
        try:
            s = np.array(item.get("s", np.zeros(d_x)), dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}.s", "expected one vector or T vectors of numbers") from exc
        if s.shape == (d_x,):
            s = np.tile(s, (T, 1))
        if s.shape != (T, d_x):
            raise DimensionError(f"{where}.s", f"({d_x},) or ({T}, {d_x})", s.shape)
        if not np.isfinite(s).all():
            raise ConfigError(f"{where}.s", "entries must be finite numbers")
        sets.append(FeatureSet(name=str(item.get("name", f"set{j}")), alpha=alpha,
                               Qbar=0.5 * Qbar + 0.5 * Qbar.T, Rbar=0.5 * Rbar + 0.5 * Rbar.T, s=s))
    cohesive = None
    if "cohesive" in raw:
        c = check_keys(raw["cohesive"], {"graph", "weight", "W"}, "features.cohesive")
        if "graph" not in c:
            raise ConfigError("features.cohesive.graph", "required: a graph name or an edge list")
        W = matrix(c.get("W", np.eye(d_x)), "features.cohesive.W", (d_x, d_x))
        W = 0.5 * W + 0.5 * W.T  # as parse.symmetric: no overflow at 1e308
        require_psd(W, "features.cohesive.W", definite=False)
        cohesive = Cohesive(graph=_graph(c["graph"], "features.cohesive.graph", n),
                            weight=number(c.get("weight", 1.0), "features.cohesive.weight", minimum=0.0),
                            W=W)
    return FeaturesTable(sets=tuple(sets), cohesive=cohesive, k=_rank(raw.get("k"), "features.k"))


def _soft(raw: Any, side: str, n: int, A: np.ndarray, d_u: int) -> SoftConstraint:
    where = f"structural.{side}"
    d_x = A.shape[0]
    local_key = "H0" if side == "actions" else "S0"
    t = check_keys(raw, {"graph", "operator", "gain", "weight", "K", "directed", local_key}, where)
    m = d_u if side == "actions" else d_x
    op = t.get("operator", "laplacian")
    if op not in OPERATORS:
        raise ConfigError(f"{where}.operator", f"expected one of {', '.join(OPERATORS)}")
    if "K" not in t and m != d_x:
        raise ConfigError(f"{where}.K", f"required when d_u != d_x: a ({m}, {d_x}) matrix")
    if side == "actions":
        M0 = matrix(t.get("H0", np.zeros((d_u, d_x))), f"{where}.H0", (d_u, d_x))
    else:
        M0 = matrix(t.get("S0", np.eye(d_x)), f"{where}.S0", (d_x, d_x))
    return SoftConstraint(
        side=side, graph=_graph(t.get("graph", "ring"), f"{where}.graph", n),
        directed=boolean(t.get("directed", False), f"{where}.directed"), operator=op,
        gain=number(t.get("gain", 1.0), f"{where}.gain"),
        weight=number(t.get("weight", 1.0), f"{where}.weight", minimum=0.0),
        K=matrix(t.get("K", np.eye(m)), f"{where}.K", (m, d_x)), M0=M0)


def _structural(raw: Any, n: int, A: np.ndarray, d_u: int) -> StructuralTable:
    raw = check_keys(raw, {"actions", "dynamics", "k"}, "structural")
    if "actions" not in raw and "dynamics" not in raw:
        raise ConfigError("structural", "expected a [structural.actions] or [structural.dynamics] table")
    sides = {side: _soft(raw[side], side, n, A, d_u) if side in raw else None
             for side in ("actions", "dynamics")}
    return StructuralTable(actions=sides["actions"], dynamics=sides["dynamics"],
                           k=_rank(raw.get("k"), "structural.k"))


def parse_tables(data: dict[str, Any], n: int, T: int, d_x: int, d_u: int,
                 A: np.ndarray | None = None) -> Tables:
    """The Section 4 tables of a parsed TOML file (``data``), for a team of n agents in R^d_x."""
    A = np.eye(d_x) if A is None else A
    tables = Tables(
        populations=_populations(data["populations"], n, d_x, d_u) if "populations" in data else (),
        features=_features(data["features"], n, T, d_x, d_u) if "features" in data else None,
        structural=_structural(data["structural"], n, A, d_u) if "structural" in data else None,
    )
    if tables.populations and (tables.features is not None or tables.structural is not None):
        raise ConfigError("populations", "[[populations]] cannot be combined with [features] or "
                          "[structural] yet: each needs its own aggregate rows")
    return tables
