"""Foxglove messages as plain dicts, and the official JSON schemas they follow.

The schemas in ``foxglove_schemas/`` (``foxglove.SceneUpdate``, ``foxglove.Log``,
``foxglove.FrameTransform``, ``foxglove.PointCloud``) are verbatim copies of the ``jsonschema``
export of the npm package
``@foxglove/schemas`` 2.1.0 (``tests/broker/test_foxglove_node.py`` checks that
they still match it). Register a channel with them and write what the builders return::

    log.channel("/scene", foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE))
    log.write("/scene", foxglove.scene_update(t, "world", x, xbar, goal), log_time_ns=t)

Times are Foxglove ``{"sec", "nsec"}`` objects built from integer nanoseconds.
"""

from __future__ import annotations

import base64
import copy
import functools
import json
import operator
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, replace
from enum import IntEnum
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from deepteams.common.errors import DimensionError, LogError

__all__ = [
    "SCENE_UPDATE",
    "LOG",
    "POINT_CLOUD",
    "FRAME_TRANSFORM",
    "SCHEMA_NAMES",
    "LogLevel",
    "SceneStyle",
    "json_schema",
    "timestamp",
    "log_message",
    "scene_update",
    "trail_update",
    "point_cloud",
    "frame_transform",
    "dashes",
]

SCENE_UPDATE = "foxglove.SceneUpdate"
LOG = "foxglove.Log"
FRAME_TRANSFORM = "foxglove.FrameTransform"
POINT_CLOUD = "foxglove.PointCloud"
SCHEMA_NAMES = (SCENE_UPDATE, LOG, FRAME_TRANSFORM, POINT_CLOUD)

Color = tuple[float, float, float, float]
"""RGBA, each in [0, 1]."""

_LINE_STRIP = 0  # foxglove.LineType: 0-1, 1-2, ...
_LINE_LOOP = 1  # 0-1, 1-2, ..., (n-1)-0
_LINE_LIST = 2  # segments 0-1, 2-3, ...
_RING_SIDES = 32
_IDENTITY_POSE = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
}


@functools.cache
def _load_schema(name: str) -> dict[str, Any]:
    if name not in SCHEMA_NAMES:
        raise LogError(f"no embedded schema {name!r}; known: {', '.join(SCHEMA_NAMES)}")
    path = resources.files("deepteams.broker").joinpath("foxglove_schemas", f"{name}.json")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise LogError(
            f"{name}.json is missing from deepteams.broker; reinstall with package data "
            "(foxglove_schemas/*.json)"
        ) from e
    schema: dict[str, Any] = json.loads(text)
    return schema


def json_schema(name: str) -> dict[str, Any]:
    """The official JSON schema ``name`` (e.g. ``SCENE_UPDATE``); a fresh copy each call."""
    return copy.deepcopy(_load_schema(name))


def timestamp(ns: int) -> dict[str, int]:
    """Foxglove time ``{"sec", "nsec"}`` of ``ns`` nanoseconds since the epoch (>= 0).

    >>> timestamp(1_500_000_000_250)
    {'sec': 1500, 'nsec': 250}
    """
    try:
        ns = operator.index(ns)
    except TypeError as e:
        raise LogError(f"timestamp must be integer nanoseconds, not {ns!r}") from e
    if ns < 0:
        raise LogError(f"timestamp {ns} ns is negative; Foxglove times start at 0")
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


class LogLevel(IntEnum):
    """``foxglove.LogLevel``."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5

    @classmethod
    def from_logging(cls, levelno: int) -> LogLevel:
        """The level of a Python ``logging`` record number (``logging.WARNING`` -> WARNING)."""
        for bound, level in ((50, cls.FATAL), (40, cls.ERROR), (30, cls.WARNING), (20, cls.INFO)):
            if levelno >= bound:
                return level
        return cls.DEBUG if levelno > 0 else cls.UNKNOWN


def _level(level: LogLevel | int | str) -> LogLevel:
    try:
        if isinstance(level, str):
            return LogLevel["WARNING" if level.upper() == "WARN" else level.upper()]
        return LogLevel(level)
    except (KeyError, ValueError) as e:
        names = ", ".join(m.name for m in LogLevel)
        raise LogError(f"log level {level!r} is not one of {names} (or 0..5)") from e


def log_message(
    timestamp_ns: int,
    level: LogLevel | int | str,
    name: str,
    message: str,
    *,
    file: str = "",
    line: int = 0,
) -> dict[str, Any]:
    """A ``foxglove.Log``: ``name`` is the process or node, ``level`` a LogLevel or its name."""
    if line < 0:
        raise LogError(f"log line {line} is negative")
    return {
        "timestamp": timestamp(timestamp_ns),
        "level": int(_level(level)),
        "message": str(message),
        "name": str(name),
        "file": str(file),
        "line": int(line),
    }


@dataclass(frozen=True)
class SceneStyle:
    """Sizes (world units, except line widths in pixels) and colors of ``scene_update``.

    The deep state and the target are drawn as rings (hollow, so the agents inside stay
    visible) with a small dot at their center. Trails: an agent's is a thin solid line (red and
    dashed when it is attacked), the deep state's (the team's center of mass) a blue dotted
    line; ``dash``/``dot`` are the lengths of a dash or dot and of the gap after it.
    """

    agent_diameter: float = 0.15
    marker_diameter: float = 0.35
    target_diameter: float = 0.45  # larger than the deep state's ring: both show when they meet
    center_diameter: float = 0.05
    line_width_px: float = 1.5
    marker_width_px: float = 3.0
    trail_width_px: float = 1.5
    com_width_px: float = 3.0
    dash: tuple[float, float] = (0.06, 0.04)
    dot: tuple[float, float] = (0.012, 0.03)
    agent_color: Color = (0.20, 0.45, 0.90, 1.0)
    attacked_color: Color = (0.90, 0.10, 0.10, 1.0)
    deep_state_color: Color = (0.10, 0.75, 0.30, 0.9)
    target_color: Color = (1.00, 0.60, 0.00, 0.9)
    edge_color: Color = (0.55, 0.55, 0.55, 0.6)
    trail_color: Color = (0.35, 0.55, 0.85, 0.55)
    com_color: Color = (0.00, 0.20, 1.00, 1.0)

    def scaled(self, factor: float) -> SceneStyle:
        """The same style with every world size times ``factor`` (for scenes of another extent)."""
        f = float(factor)
        if not (np.isfinite(f) and f > 0):
            raise LogError(f"scale factor {factor!r} must be finite and > 0")
        return replace(
            self,
            agent_diameter=self.agent_diameter * f,
            marker_diameter=self.marker_diameter * f,
            target_diameter=self.target_diameter * f,
            center_diameter=self.center_diameter * f,
            dash=(self.dash[0] * f, self.dash[1] * f),
            dot=(self.dot[0] * f, self.dot[1] * f),
        )


def _color(rgba: Color) -> dict[str, float]:
    r, g, b, a = (float(c) for c in rgba)
    return {"r": r, "g": g, "b": b, "a": a}


def _point3(field: str, p: ArrayLike) -> dict[str, float]:
    v = np.asarray(p, dtype=float)
    if v.shape not in ((2,), (3,)):
        raise DimensionError(field, "(2,) or (3,)", v.shape)
    if not np.isfinite(v).all():
        raise LogError(f"{field} = {v.tolist()} is not finite; cannot draw it")
    x, y, z = (*v.tolist(), 0.0)[:3]
    return {"x": x, "y": y, "z": z}


def _points3(field: str, path: ArrayLike) -> np.ndarray:
    """A path as an (m, 3) array (z = 0 for 2-D paths); rows that are not finite are dropped."""
    v = np.asarray(path, dtype=float)
    if v.ndim != 2 or v.shape[1] not in (2, 3):
        raise DimensionError(field, "(m, 2) or (m, 3)", v.shape)
    v = v[np.isfinite(v).all(axis=1)]
    return v if v.shape[1] == 3 else np.column_stack([v, np.zeros(len(v))])


def _entity(
    time: dict[str, int], frame_id: str, entity_id: str, *, spheres: list[Any], lines: list[Any]
) -> dict[str, Any]:
    return {
        "timestamp": time,
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": [],
        "models": [],
    }


def _sphere(position: dict[str, float], diameter: float, rgba: Color) -> dict[str, Any]:
    return {
        "pose": {"position": dict(position), "orientation": dict(_IDENTITY_POSE["orientation"])},
        "size": {"x": float(diameter), "y": float(diameter), "z": float(diameter)},
        "color": _color(rgba),
    }


def _line(kind: int, points: Sequence[dict[str, float]], rgba: Color, width_px: float) -> dict[str, Any]:
    return {
        "type": kind,
        "pose": {"position": dict(_IDENTITY_POSE["position"]),  # fresh dicts, no deepcopy: a
                 "orientation": dict(_IDENTITY_POSE["orientation"])},  # scene has one per line
        "thickness": float(width_px),
        "scale_invariant": True,
        "points": list(points),
        "color": _color(rgba),
        "colors": [],
        "indices": [],
    }


def _xyz(rows: np.ndarray) -> list[dict[str, float]]:
    return [{"x": x, "y": y, "z": z} for x, y, z in rows.tolist()]


def dashes(path: ArrayLike, on: float, off: float) -> np.ndarray:
    """The dashes of a polyline as segment end points, pairs of rows for a LINE_LIST.

    Measured along the path: ``on`` drawn, ``off`` skipped, repeated from the first point, so
    the pattern does not depend on how far apart the points are. ``path``: (m, d) rows.

    >>> dashes([[0.0, 0.0], [1.0, 0.0]], 0.25, 0.25).tolist()
    [[0.0, 0.0], [0.25, 0.0], [0.5, 0.0], [0.75, 0.0]]
    """
    p = np.asarray(path, dtype=float)
    if p.ndim != 2:
        raise DimensionError("path", "(m, d)", p.shape)
    if not (on > 0 and off >= 0):
        raise LogError(f"dash {on!r} must be > 0 and gap {off!r} >= 0")
    if len(p) < 2:
        return np.zeros((0, p.shape[1]))
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 0:
        return np.zeros((0, p.shape[1]))
    period = on + off
    starts = np.arange(0.0, total, period)
    ends = np.minimum(starts + on, total)
    keep = ends > starts
    along = np.column_stack([starts[keep], ends[keep]]).ravel()
    out = np.column_stack([np.interp(along, cum, p[:, c]) for c in range(p.shape[1])])
    return out


def _trail(path: np.ndarray, rgba: Color, width_px: float,
           pattern: tuple[float, float] | None) -> list[dict[str, Any]]:
    if len(path) < 2:
        return []
    if pattern is None:
        return [_line(_LINE_STRIP, _xyz(path), rgba, width_px)]
    pts = dashes(path, *pattern)
    return [_line(_LINE_LIST, _xyz(pts), rgba, width_px)] if len(pts) else []


_RING_UNIT = [(float(np.cos(t)), float(np.sin(t))) for t in np.linspace(0.0, 2 * np.pi, _RING_SIDES,
                                                                          endpoint=False)]


def _ring(center: dict[str, float], diameter: float, rgba: Color, width_px: float) -> dict[str, Any]:
    r = diameter / 2
    cx, cy, cz = center["x"], center["y"], center["z"]
    pts = [{"x": cx + r * c, "y": cy + r * s, "z": cz} for c, s in _RING_UNIT]
    return _line(_LINE_LOOP, pts, rgba, width_px)


def scene_update(
    timestamp_ns: int,
    frame_id: str,
    agents: ArrayLike,
    deep_state: ArrayLike,
    target: ArrayLike,
    attacked: Collection[int] = frozenset(),
    edges: Sequence[tuple[int, int]] | None = None,
    *,
    trails: Mapping[int, ArrayLike] | None = None,
    com_trail: ArrayLike | None = None,
    style: SceneStyle = SceneStyle(),  # noqa: B008 (frozen, so sharing the default is safe)
    spheres: Collection[int] | None = None,
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` of the swarm at one instant, and the paths so far.

    Entities: ``agent/<i>`` (a sphere per agent, red if ``i`` is in ``attacked``; metadata
    ``attacked`` = "true"/"false"; ``spheres``: only these agents, e.g. the attacked ones when
    the swarm itself is a :func:`point_cloud`; None: every agent), ``deep_state`` and
    ``target`` (a ring of their own color around a small dot, so agents inside stay visible)
    and, when ``edges`` is given, ``graph``: one line list with a segment per edge ``(i, j)``
    (no lines for an empty list, so the previous graph is cleared). With ``trails`` and
    ``com_trail``: the entities of :func:`trail_update` too. In a 2-D scene the rings and
    trails are drawn one agent diameter above the plane (z), over the agents' spheres.

    ``agents``: positions, shape (n, 2) or (n, 3) (z = 0 when 2-D); ``deep_state`` and
    ``target``: the position part, shape (2,) or (3,).
    """
    pos = np.asarray(agents, dtype=float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise DimensionError("agents", "(n, 2) or (n, 3)", pos.shape)
    n = pos.shape[0]
    bad = [i for i in attacked if not 0 <= operator.index(i) < n]
    if bad:
        raise LogError(f"attacked agents {sorted(bad)[:5]} are not in 0..{n - 1}")
    time = timestamp(timestamp_ns)
    drawn = range(n) if spheres is None else sorted({operator.index(i) for i in spheres})
    if any(not 0 <= i < n for i in drawn):
        raise LogError(f"spheres of agents outside 0..{n - 1}")
    shown = pos[list(drawn)] if edges is None else pos
    finite = np.isfinite(shown).all(axis=1)
    if not finite.all():  # the first agent that is not, by name
        j = int(np.argmin(finite))
        _point3(f"agents[{drawn[j] if edges is None else j}]", shown[j])
    hit = {operator.index(i) for i in attacked}
    # A flat scene: markers and trails just above the agents' spheres, so none hides them.
    lift = style.agent_diameter if pos.shape[1] == 2 else 0.0
    entities = []
    # One conversion for the agents drawn (per-agent checks were a fifth of a 100-agent scene's time).
    for i, v in zip(drawn, pos[list(drawn)].tolist(), strict=True):
        p = {"x": v[0], "y": v[1], "z": v[2] if len(v) == 3 else 0.0}
        color = style.attacked_color if i in hit else style.agent_color
        sphere = _sphere(p, style.agent_diameter, color)
        entity = _entity(time, frame_id, f"agent/{i}", spheres=[sphere], lines=[])
        entity["metadata"] = [
            {"key": "index", "value": str(i)},
            {"key": "attacked", "value": "true" if i in hit else "false"},
        ]
        entities.append(entity)
    for entity_id, where, color, diameter in (
        ("deep_state", deep_state, style.deep_state_color, style.marker_diameter),
        ("target", target, style.target_color, style.target_diameter),
    ):
        center = _point3(entity_id, where)
        center["z"] += lift
        dot = _sphere(center, style.center_diameter, color)
        ring = _ring(center, diameter, color, style.marker_width_px)
        entities.append(_entity(time, frame_id, entity_id, spheres=[dot], lines=[ring]))
    if edges is not None:
        points = [{"x": v[0], "y": v[1], "z": v[2] if len(v) == 3 else 0.0} for v in pos.tolist()]
        lines = _graph_lines(points, edges, style)
        entities.append(_entity(time, frame_id, "graph", spheres=[], lines=lines))
    if trails is not None or com_trail is not None:
        entities += _trail_entities(time, frame_id, n, pos.shape[1], hit, trails, com_trail, style)
    return {"deletions": [], "entities": entities}


def trail_update(
    timestamp_ns: int,
    frame_id: str,
    n: int,
    dim: int,
    trails: Mapping[int, ArrayLike],
    com_trail: ArrayLike | None = None,
    attacked: Collection[int] = frozenset(),
    *,
    style: SceneStyle = SceneStyle(),  # noqa: B008
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` of the paths so far: ``trails`` (agent -> its positions,
    (m, 2) or (m, 3), oldest first) as ``trail/<i>``, a line strip, red and dashed for an
    attacked agent; ``com_trail`` (the deep state's positions) as ``trail/deep_state``, blue
    dotted. Rows that are not finite (steps not seen) are left out; in a 2-D scene (``dim``)
    they are drawn one agent diameter above the plane. ``n``: the number of agents."""
    hit = {operator.index(i) for i in attacked}
    entities = _trail_entities(timestamp(timestamp_ns), frame_id, n, dim, hit, trails, com_trail, style)
    return {"deletions": [], "entities": entities}


def _trail_entities(time: dict[str, int], frame_id: str, n: int, dim: int, hit: Collection[int],
                    trails: Mapping[int, ArrayLike] | None, com_trail: ArrayLike | None,
                    style: SceneStyle) -> list[dict[str, Any]]:
    lift = style.agent_diameter if dim == 2 else 0.0
    entities = []
    for i, path in sorted((trails or {}).items()):
        i = operator.index(i)
        if not 0 <= i < n:
            raise LogError(f"trail of agent {i}: not in 0..{n - 1}")
        rows = _points3(f"trails[{i}]", path) + [0.0, 0.0, lift]
        lines = (_trail(rows, style.attacked_color, style.trail_width_px, style.dash) if i in hit
                 else _trail(rows, style.trail_color, style.trail_width_px, None))
        entities.append(_entity(time, frame_id, f"trail/{i}", spheres=[], lines=lines))
    if com_trail is not None:
        rows = _points3("com_trail", com_trail) + [0.0, 0.0, lift]
        lines = _trail(rows, style.com_color, style.com_width_px, style.dot)
        entities.append(_entity(time, frame_id, "trail/deep_state", spheres=[], lines=lines))
    return entities


_FLOAT32 = 7  # foxglove.NumericType
_UINT32 = 6
_CLOUD_FIELDS = [{"name": "x", "offset": 0, "type": _FLOAT32}, {"name": "y", "offset": 4, "type": _FLOAT32},
                 {"name": "z", "offset": 8, "type": _FLOAT32},
                 {"name": "rgba", "offset": 12, "type": _UINT32}]
_CLOUD_DTYPE = np.dtype([("xyz", "<f4", (3,)), ("rgba", "<u4")])
_F32_MAX = float(np.finfo(np.float32).max)


def pack_rgba(colors: ArrayLike) -> np.ndarray:
    """Colors in [0, 1], (n, 4) or one (4,), as :func:`point_cloud`'s packed uint32 ``rgba``
    field: 0xAARRGGBB (bytes b, g, r, a), what Lichtblick's "RGBA" color mode shows as r, g, b,
    a (bytes stored r, g, b, a showed blue as orange)."""
    c = np.clip(np.rint(np.asarray(colors, dtype=float) * 255.0), 0, 255).astype(np.uint32)
    return (c[..., 3] << 24) | (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]


def point_cloud(timestamp_ns: int, frame_id: str, points: ArrayLike,
                colors: ArrayLike | None = None, *, color: Color = SceneStyle.agent_color,
                rgba: np.ndarray | None = None) -> dict[str, Any]:
    """A ``foxglove.PointCloud`` of every agent in one message (one entity whatever n is):
    ``points`` (n, 2) or (n, 3) (z = 0 when 2-D; rows that are not finite, or not as float32,
    are left out),
    packed as float32 x, y, z and a uint32 ``rgba`` field (:func:`pack_rgba`), ``colors``
    (n, 4) in [0, 1] per point, else ``color`` for all; or ``rgba``, the colors already packed
    (n,) (a caller that draws the same colors step after step packs them once). Vectorized: a
    cloud of 10^5 agents is 1.6 MB of packed points, built at numpy speed."""
    pos = np.asarray(points, dtype=float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise DimensionError("points", "(n, 2) or (n, 3)", pos.shape)
    n = pos.shape[0]
    if rgba is not None:
        packed = np.asarray(rgba, dtype=np.uint32)
        if packed.shape != (n,):
            raise DimensionError("rgba", f"({n},)", packed.shape)
    elif colors is not None:
        given = np.asarray(colors, dtype=float)
        if given.shape != (n, 4):
            raise DimensionError("colors", f"({n}, 4)", given.shape)
        packed = pack_rgba(given)
    else:
        packed = pack_rgba(color)  # one for all
    keep = (np.abs(pos) <= _F32_MAX).all(axis=1)  # NaN, infinities and beyond float32: left out
    if not keep.all():
        pos = pos[keep]
        packed = packed[keep] if packed.ndim else packed
    rows = np.zeros((pos.shape[0], 4), dtype="<f4")  # x, y, z and the rgba field's 4 bytes
    rows[:, :pos.shape[1]] = pos
    rows.view("<u4")[:, 3] = packed
    return {
        "timestamp": timestamp(timestamp_ns),
        "frame_id": str(frame_id),
        "pose": {"position": dict(_IDENTITY_POSE["position"]),
                 "orientation": dict(_IDENTITY_POSE["orientation"])},
        "point_stride": _CLOUD_DTYPE.itemsize,
        "fields": [dict(f) for f in _CLOUD_FIELDS],
        "data": base64.b64encode(rows.tobytes()).decode("ascii"),
    }


def frame_transform(timestamp_ns: int, parent: str, child: str,
                    translation: ArrayLike = (0.0, 0.0, 0.0)) -> dict[str, Any]:
    """A ``foxglove.FrameTransform``: ``child`` at ``translation`` in ``parent``, not rotated.

    Published once at the start (``/deepteams/tf``) so that viewers know the ``world`` frame
    before the first scene arrives.
    """
    return {
        "timestamp": timestamp(timestamp_ns),
        "parent_frame_id": str(parent),
        "child_frame_id": str(child),
        "translation": _point3("translation", translation),
        "rotation": dict(_IDENTITY_POSE["orientation"]),
    }


def _graph_lines(
    points: list[dict[str, float]], edges: Sequence[tuple[int, int]], style: SceneStyle
) -> list[dict[str, Any]]:
    n = len(points)
    indices: list[int] = []
    for k, (i, j) in enumerate(edges):
        i, j = operator.index(i), operator.index(j)
        if not (0 <= i < n and 0 <= j < n):
            raise LogError(f"edges[{k}] = ({i}, {j}): agent index outside 0..{n - 1}")
        indices += [i, j]
    if not indices:
        return []
    line = _line(_LINE_LIST, points, style.edge_color, style.line_width_px)
    line["indices"] = indices
    return [line]
