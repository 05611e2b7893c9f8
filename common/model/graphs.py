"""Graphs of the swarm: who talks to whom (consensus) and who is coupled to whom (the cohesive
cost and the soft structural constraints of Section 4B). The one graph module of the project.

A communication graph on ``n`` agents is a symmetric boolean ``np.ndarray`` of shape (n, n)
with a ``False`` diagonal: ``adj[i, j]`` is ``True`` when agents ``i`` and ``j`` exchange
values. Every builder checks that the graph is connected, because average consensus cannot
reach the average of a disconnected graph. A coupling graph of a scenario table may be weighted
and directed: :func:`weighted` builds it from a table's graph (a name or an edge list).

>>> ring(4).astype(int)
array([[0, 1, 0, 1],
       [1, 0, 1, 0],
       [0, 1, 0, 1],
       [1, 0, 1, 0]])
>>> build("star", 4).sum(axis=1)
array([3, 1, 1, 1])
"""

from __future__ import annotations

import operator
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist

from deepteams.common.errors import ConfigError, DimensionError, GraphError

__all__ = [
    "TOPOLOGIES",
    "build",
    "check_adjacency",
    "complete",
    "degrees",
    "erdos_renyi",
    "from_edge_list",
    "grid",
    "k_nearest",
    "laplacian",
    "neighbors",
    "path",
    "random_geometric",
    "require_connected",
    "ring",
    "star",
    "weighted",
]

TOPOLOGIES: tuple[str, ...] = (
    "complete",
    "ring",
    "path",
    "star",
    "grid",
    "geometric",
    "knn",
    "erdos-renyi",
    "edges",
)
"""Names accepted by :func:`build`."""


# --------------------------------------------------------------------------- checks


def check_adjacency(adj: np.ndarray) -> np.ndarray:
    """Validate an adjacency matrix and return it as a boolean array of shape (n, n).

    >>> check_adjacency(np.array([[0, 1], [1, 0]])).dtype
    dtype('bool')
    """
    a = np.asarray(adj)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] < 1:
        raise GraphError(
            f"adjacency must be a square matrix of shape (n, n) with n >= 1, found {a.shape}"
        )
    if a.dtype != bool:
        if not np.all((a == 0) | (a == 1)):
            raise GraphError("adjacency entries must be 0/1 or booleans; threshold it first")
        a = a.astype(bool)
    if np.any(np.diag(a)):
        i = int(np.flatnonzero(np.diag(a))[0])
        raise GraphError(f"adjacency has a self loop at node {i}; clear the diagonal")
    if not np.array_equal(a, a.T):
        i, j = (int(v) for v in np.argwhere(a != a.T)[0])
        raise GraphError(
            f"adjacency is not symmetric (adj[{i}, {j}] != adj[{j}, {i}]); "
            "links are two-way: use adj | adj.T"
        )
    return a


def require_connected(adj: np.ndarray) -> np.ndarray:
    """Return ``adj`` (validated, boolean) if the graph is connected, else raise GraphError.

    >>> require_connected(np.zeros((2, 2), dtype=bool))
    Traceback (most recent call last):
    ...
    deepteams.common.errors.GraphError: graph is disconnected: 2 components; ...
    """
    a = check_adjacency(adj)
    k, _ = connected_components(a, directed=False)
    if k > 1:
        raise GraphError(
            f"graph is disconnected: {k} components; the average is unreachable; "
            "increase the radius/k/p or choose another topology"
        )
    return a


def _check_n(n: int, minimum: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < minimum:
        raise GraphError(f"number of agents n must be an integer >= {minimum}, found {n!r}")
    return int(n)


def _check_positions(positions: np.ndarray) -> np.ndarray:
    x = np.asarray(positions, dtype=float)
    if x.ndim != 2 or x.shape[0] < 1:
        raise DimensionError("positions", "(n, d)", x.shape)
    if not np.all(np.isfinite(x)):
        raise GraphError("positions contain NaN or inf; give finite coordinates")
    return x


def _from_pairs(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    adj = np.zeros((n, n), dtype=bool)
    adj[i, j] = True
    adj[j, i] = True
    np.fill_diagonal(adj, False)
    return adj


# --------------------------------------------------------------------------- builders


def complete(n: int) -> np.ndarray:
    """Every agent talks to every other, shape (n, n).

    >>> complete(3).astype(int)
    array([[0, 1, 1],
           [1, 0, 1],
           [1, 1, 0]])
    """
    n = _check_n(n)
    return require_connected(~np.eye(n, dtype=bool))


def ring(n: int) -> np.ndarray:
    """Cycle ``0 - 1 - ... - (n-1) - 0``, shape (n, n); n = 2 is a single edge."""
    n = _check_n(n)
    i = np.arange(n)
    return require_connected(_from_pairs(n, i, (i + 1) % n))


def path(n: int) -> np.ndarray:
    """Line ``0 - 1 - ... - (n-1)``, shape (n, n).

    >>> path(3).astype(int)
    array([[0, 1, 0],
           [1, 0, 1],
           [0, 1, 0]])
    """
    n = _check_n(n)
    i = np.arange(n - 1)
    return require_connected(_from_pairs(n, i, i + 1))


def star(n: int, center: int = 0) -> np.ndarray:
    """Hub ``center`` linked to every other agent, shape (n, n)."""
    n = _check_n(n)
    if not 0 <= center < n:
        raise GraphError(f"star center must be in [0, {n - 1}], found {center}")
    return require_connected(_from_pairs(n, np.full(n, center), np.arange(n)))


def _grid_shape(n: int, cols: int | None) -> tuple[int, int]:
    if cols is None:
        rows = max(r for r in range(1, int(np.sqrt(n)) + 1) if n % r == 0)
        return rows, n // rows
    if isinstance(cols, bool) or not isinstance(cols, int | np.integer) or cols < 1:
        raise GraphError(f"grid cols must be a positive integer, found {cols!r}")
    if n % cols:
        raise GraphError(
            f"grid: n = {n} agents do not fill rows of {cols} columns; "
            f"choose cols dividing n or leave cols unset for a near-square grid"
        )
    return n // cols, int(cols)


def grid(n: int, cols: int | None = None) -> np.ndarray:
    """2-D lattice of ``rows x cols == n`` agents, node ``r * cols + c``, shape (n, n).

    Without ``cols`` the most square factorization is used (a prime ``n`` gives ``1 x n``,
    i.e. a path).

    >>> grid(4).astype(int)
    array([[0, 1, 1, 0],
           [1, 0, 0, 1],
           [1, 0, 0, 1],
           [0, 1, 1, 0]])
    """
    n = _check_n(n)
    rows, cols = _grid_shape(n, cols)
    idx = np.arange(n).reshape(rows, cols)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    return require_connected(_from_pairs(n, i, j))


def random_geometric(positions: np.ndarray, radius: float) -> np.ndarray:
    """Link agents at Euclidean distance ``<= radius``; positions shape (n, d)."""
    x = _check_positions(positions)
    if not np.isfinite(radius) or radius <= 0:
        raise GraphError(f"geometric radius must be a positive number, found {radius!r}")
    adj = cdist(x, x) <= radius
    np.fill_diagonal(adj, False)
    return require_connected(adj)


def k_nearest(positions: np.ndarray, k: int) -> np.ndarray:
    """Link each agent to its ``k`` nearest others, symmetrized (either way suffices).

    Positions shape (n, d); ties are broken by the lower index.
    """
    x = _check_positions(positions)
    n = x.shape[0]
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= n - 1:
        raise GraphError(f"knn k must be an integer in [1, n-1] = [1, {n - 1}], found {k!r}")
    d = cdist(x, x)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, axis=1, kind="stable")[:, :k]
    return require_connected(_from_pairs(n, np.repeat(np.arange(n), k), nearest.ravel()))


def erdos_renyi(n: int, p: float, seed: int | np.random.Generator = 0) -> np.ndarray:
    """G(n, p): each of the n(n-1)/2 links present independently with probability ``p``."""
    n = _check_n(n)
    if not 0.0 <= p <= 1.0:
        raise GraphError(f"erdos-renyi p must be in [0, 1], found {p!r}")
    rng = np.random.default_rng(seed)
    upper = np.triu(rng.random((n, n)) < p, k=1)
    return require_connected(upper | upper.T)


def _is_path(source: str | os.PathLike[str]) -> bool:
    """A ``Path``, an existing file, or one line that is not an edge ``"i j"``."""
    if isinstance(source, os.PathLike):
        return True
    one_line = "\n" not in source
    return one_line and (Path(source).is_file() or len(source.split("#", 1)[0].split()) != 2)


def _edge_lines(source: str | os.PathLike[str]) -> list[str]:
    if _is_path(source):
        try:
            return Path(source).read_text().splitlines()
        except OSError as e:
            raise GraphError(f"cannot read edge list {os.fspath(source)!r}: {e}") from e
    return os.fspath(source).splitlines()


def _parse_edge(where: str, tokens: Iterable[Any], n: int) -> tuple[int, int]:
    try:
        if isinstance(tokens, list):  # tokens of a text line
            i, j = (int(t) for t in tokens)
        else:  # an (i, j) pair given by the caller
            i, j = (operator.index(t) for t in tokens)
    except (TypeError, ValueError):
        raise GraphError(
            f"edge list {where}: expected two integer node indices 'i j', found {tokens!r}"
        ) from None
    if not (0 <= i < n and 0 <= j < n):
        raise GraphError(f"edge list {where}: node index out of range [0, {n - 1}]: {i} {j}")
    if i == j:
        raise GraphError(f"edge list {where}: self loop {i} {j}; remove it")
    return i, j


def from_edge_list(
    path_or_text: str | os.PathLike[str] | Iterable[tuple[int, int]], n: int
) -> np.ndarray:
    """Graph from an edge list: lines ``"i j"`` (0-based), ``#`` starts a comment.

    ``path_or_text`` is a path (a ``Path``, or a string naming an existing file), the text
    itself, or an iterable of ``(i, j)`` pairs. Repeated edges are allowed.

    >>> from_edge_list("# two links\\n0 1\\n1 2  # the second\\n", 3).astype(int)
    array([[0, 1, 0],
           [1, 0, 1],
           [0, 1, 0]])
    """
    n = _check_n(n)
    if isinstance(path_or_text, str | os.PathLike):
        lines = enumerate(_edge_lines(path_or_text), start=1)
        stripped = ((k, line.split("#", 1)[0].split()) for k, line in lines)
        pairs = [_parse_edge(f"line {k}", tokens, n) for k, tokens in stripped if tokens]
    else:
        pairs = [_parse_edge(f"edge {k}", pair, n) for k, pair in enumerate(path_or_text)]
    ij = np.array(pairs, dtype=int).reshape(-1, 2)
    return require_connected(_from_pairs(n, ij[:, 0], ij[:, 1]))


def _need(name: str, param: str, value: Any) -> Any:
    """``value``, which topology ``name`` needs; GraphError when it is missing."""
    if value is None:
        raise GraphError(f"topology {name!r} needs {param}=...; pass it to build()")
    return value


def build(
    name: str,
    n: int,
    positions: np.ndarray | None = None,
    *,
    radius: float | None = None,
    k: int | None = None,
    p: float | None = None,
    seed: int = 0,
    edges: str | os.PathLike[str] | Iterable[tuple[int, int]] | None = None,
) -> np.ndarray:
    """Build the topology ``name`` (one of :data:`TOPOLOGIES`) on ``n`` agents, shape (n, n).

    ``geometric`` needs ``positions`` (n, d) and ``radius``; ``knn`` needs ``positions``
    and ``k``; ``erdos-renyi`` needs ``p`` (and uses ``seed``); ``edges`` needs ``edges``.
    Parameters that a topology does not use are ignored.

    >>> build("path", 3).astype(int)
    array([[0, 1, 0],
           [1, 0, 1],
           [0, 1, 0]])
    """
    if name not in TOPOLOGIES:
        raise GraphError(f"unknown topology {name!r}; choose one of {', '.join(TOPOLOGIES)}")
    n = _check_n(n)
    if name in ("geometric", "knn"):
        x = _check_positions(_need(name, "positions", positions))
        if x.shape[0] != n:
            raise DimensionError("positions", f"({n}, d)", x.shape)
        if name == "geometric":
            return random_geometric(x, _need(name, "radius", radius))
        return k_nearest(x, _need(name, "k", k))
    if name == "erdos-renyi":
        return erdos_renyi(n, _need(name, "p", p), seed)
    if name == "edges":
        return from_edge_list(_need(name, "edges", edges), n)
    builders = {"complete": complete, "ring": ring, "path": path, "star": star, "grid": grid}
    return builders[name](n)


# --------------------------------------------------------------------------- queries


def degrees(adj: np.ndarray) -> np.ndarray:
    """Number of neighbours of each agent, shape (n,), dtype int.

    >>> degrees(path(3))
    array([1, 2, 1])
    """
    return check_adjacency(adj).sum(axis=1).astype(int)


def neighbors(adj: np.ndarray, i: int) -> list[int]:
    """Sorted neighbours of agent ``i``.

    >>> neighbors(ring(5), 0)
    [1, 4]
    """
    a = check_adjacency(adj)
    if not 0 <= i < a.shape[0]:
        raise GraphError(f"node {i} is not in the graph of {a.shape[0]} agents")
    return [int(j) for j in np.flatnonzero(a[i])]


def laplacian(adj: np.ndarray) -> np.ndarray:
    """Graph Laplacian ``L = D - S`` of the symmetrized graph S = (A + A') / 2, float (n, n)
    (x' L x only sees the symmetric part; for a communication graph S = A).

    >>> laplacian(path(3))
    array([[ 1., -1.,  0.],
           [-1.,  2., -1.],
           [ 0., -1.,  1.]])
    """
    a = np.asarray(adj)
    a = (check_adjacency(a) if a.dtype == bool else a).astype(float)
    s = 0.5 * (a + a.T)
    return np.diag(s.sum(axis=1)) - s


def weighted(spec: str | Iterable, n: int, where: str, *, directed: bool = False) -> np.ndarray:
    """Weighted adjacency (n, n) of ``"ring" | "complete" | "path" | "star"`` or an edge list.

    An edge list is ``[[i, j], ...]`` or ``[[i, j, w], ...]`` (as parsed by common/model/tables.py);
    undirected unless ``directed`` (then ``[i, j]`` sets only A[i, j]: agent i looks at agent j).

    >>> weighted("path", 3, "g")
    array([[0., 1., 0.],
           [1., 0., 1.],
           [0., 1., 0.]])
    """
    A = np.zeros((n, n))
    if isinstance(spec, str):
        if spec not in ("ring", "complete", "path", "star"):
            raise ConfigError(where, "expected one of ring, complete, path, star or an edge list, "
                                     f"found {spec!r}")
        if spec == "complete":
            return np.ones((n, n)) - np.eye(n)
        edges = [(i, i + 1, 1.0) for i in range(n - 1)]
        if spec == "ring" and n > 2:
            edges.append((n - 1, 0, 1.0))
        if spec == "star":
            edges = [(0, i, 1.0) for i in range(1, n)]
        directed = False
    else:
        edges = []
        for e, item in enumerate(spec):
            item = list(item)
            ok = len(item) in (2, 3) and all(
                isinstance(v, int | np.integer) and not isinstance(v, bool) and 0 <= v < n for v in item[:2])
            if not ok or (len(item) == 3 and not isinstance(item[2], int | float)):
                raise ConfigError(f"{where}[{e}]", f"expected [i, j] or [i, j, weight], ids in 0..{n - 1}")
            if item[0] == item[1]:
                raise ConfigError(f"{where}[{e}]", "self-loops are not edges")
            edges.append((int(item[0]), int(item[1]), float(item[2]) if len(item) == 3 else 1.0))
    for i, j, w in edges:
        A[i, j] += w
        if not directed:
            A[j, i] += w
    return A
