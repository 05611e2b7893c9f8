"""The derived Foxglove channels: scene and plots from the latest states, log lines from events.

Topics start with ``/`` (never a Zenoh key, never replayed); their names and schemas are in
:mod:`.layout`. ``/deepteams/scene`` (``foxglove.SceneUpdate`` on every Deep message: a sphere
per agent at its latest state, the scenario's attacked agents in red, the deep state and the
target s as rings, and the paths so far: a trail per agent for at most :data:`TRAIL_AGENTS`
of them (:func:`trail_agents`; the attacked ones red and dashed) and the deep state's, the
team's center of mass, blue and dotted; each of at most :data:`TRAIL_POINTS` points),
``/deepteams/tf`` (``foxglove.FrameTransform``: the
``world`` frame, once at the start), ``/deepteams/log`` (``foxglove.Log``),
``/deepteams/plot/deep_state``, ``/deepteams/plot/team_cost`` (needs the scenario),
``/deepteams/plot/solve`` (slack and solve times) and ``/deepteams/plot/consensus`` (consensus
mode: the error after each round).

Dimensions: a state is drawn at itself in 2-D and 3-D, at (x, 0) in 1-D and at its first two
components for d_x > 3 (:func:`position`); the plots carry the full vectors.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from deepteams.broker import foxglove
from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    PLOT_CONSENSUS_TOPIC,
    PLOT_COST_TOPIC,
    PLOT_DEEP_TOPIC,
    PLOT_SCHEMAS,
    PLOT_SOLVE_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    WORLD_FRAME,
)
from deepteams.common.model.cost import step_costs
from deepteams.common.model.scenario import Scenario
from deepteams.common.wire import CLOUD, SUPERVISOR, Deep, Event, Round, State

__all__ = ["Derived", "derived_schemas", "event_line", "fault_line", "position", "trail_agents",
           "scene_style", "TRAIL_AGENTS", "TRAIL_POINTS", "trail_steps"]

TRAIL_AGENTS = 30
"""At most this many agents get a trail (the paper's figures show 30); every agent a sphere."""

TRAIL_POINTS = 256
"""A trail has at most this many points (:func:`trail_steps`): the full path up to that many
steps, the last half of them and a thinned earlier part beyond. Every scene update carries
every trail (a viewer that seeks shows the last update only), so without a bound a step's scene
grew with the steps so far: 400 KB of JSON at step 300 of a 100-agent run."""

_EVENT_LEVELS = {"straggled": foxglove.LogLevel.WARNING, "attack": foxglove.LogLevel.WARNING,
                 "left": foxglove.LogLevel.WARNING, "infeasible": foxglove.LogLevel.ERROR,
                 "failed": foxglove.LogLevel.ERROR}


def derived_schemas() -> dict[str, tuple[str, Mapping[str, Any]]]:
    """Schema name and JSON Schema of every derived topic."""
    return {
        SCENE_TOPIC: (foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE)),
        LOG_TOPIC: (foxglove.LOG, foxglove.json_schema(foxglove.LOG)),
        TF_TOPIC: (foxglove.FRAME_TRANSFORM, foxglove.json_schema(foxglove.FRAME_TRANSFORM)),
        **PLOT_SCHEMAS,
    }


def event_line(msg: Event) -> tuple[foxglove.LogLevel, str, str]:
    """An Event as a ``/deepteams/log`` line: its level, who sent it, the text."""
    level = _EVENT_LEVELS.get(msg.kind, foxglove.LogLevel.INFO)
    text = f"[{msg.kind}] step {msg.step}: {msg.text}" if msg.step >= 0 else f"[{msg.kind}] {msg.text}"
    return level, _who(msg.sender), text


def position(v: np.ndarray) -> np.ndarray:
    """Where to draw a state: itself in 2-D or 3-D, (x, 0) in 1-D, the first two entries else."""
    v = np.asarray(v, dtype=float)
    if v.size == 1:
        return np.array([v[0], 0.0])
    return v if v.size in (2, 3) else v[:2]


_position = position


def trail_agents(n: int, attacked: tuple[int, ...] = (), limit: int = TRAIL_AGENTS) -> list[int]:
    """The agents drawn with a trail: all of them up to ``limit``; else the attacked ones and
    evenly spaced others (always agent 0), ``limit`` in all, sorted.

    >>> trail_agents(5), trail_agents(100, (7,), limit=4)
    ([0, 1, 2, 3, 4], [0, 7, 25, 50])
    """
    if n <= limit:
        return list(range(n))
    chosen = {i for i in attacked if 0 <= i < n}
    spaced = np.linspace(0, n, limit, endpoint=False).astype(int).tolist()
    for i in [*spaced, *range(n)]:  # evenly spaced first; any other to fill a collision
        if len(chosen) >= limit:
            break
        chosen.add(i)
    return sorted(chosen)[:limit]


def scene_style(sc: Scenario | None) -> foxglove.SceneStyle:
    """The default style scaled to the scenario's extent (initial states and targets), with
    agents small enough that n of them do not cover each other where they start."""
    if sc is None:
        return foxglove.SceneStyle()
    pts = np.array([position(v) for v in (*sc.x0, *sc.s)])
    extent = float(np.max(np.ptp(pts, axis=0))) if len(pts) else 0.0
    # The default sizes suit a scene about 2 units across.
    style = foxglove.SceneStyle().scaled(min(max(extent / 2.0, 0.05), 1e3)) if extent > 0 else \
        foxglove.SceneStyle()
    start = np.array([position(v) for v in sc.x0])
    spread = float(np.max(np.ptp(start, axis=0))) if len(start) > 1 else 0.0
    if spread > 0:
        room = 0.6 * spread / sc.n ** (1 / start.shape[1])  # n agents in a square (cube)
        style = replace(style, agent_diameter=min(style.agent_diameter, room))
    return style


def trail_steps(steps: Mapping[int, Any], limit: int = TRAIL_POINTS) -> list[int]:
    """The steps (keys of ``steps``, >= 0) a trail draws, in order: all of them up to ``limit``;
    beyond, every one of the last ``limit // 2`` steps and, before them, the multiples of the
    smallest power of 2 that keeps the others within ``limit - limit // 2``. O(limit) lookups
    and one pass over the keys for the last step (``max``, at C speed; states may arrive out of
    order): a scene update no longer grows with the length of the run, and a step's points stay
    put while the run goes on (the stride only doubles now and then).

    >>> trail_steps(dict.fromkeys(range(10)), limit=8)
    [0, 2, 4, 6, 7, 8, 9]
    """
    if len(steps) <= limit:
        return sorted(steps)
    last = max(steps)
    recent = last - limit // 2 + 1
    stride = 1
    while -(-recent // stride) > limit - limit // 2:
        stride *= 2
    return [k for k in (*range(0, recent, stride), *range(recent, last + 1)) if k in steps]


def _path(by_step: Mapping[int, np.ndarray], dim: int) -> np.ndarray:
    """The positions of a path that its trail draws (:func:`trail_steps`) in step order, those
    of the scene's dimension only."""
    rows = [by_step[k] for k in trail_steps(by_step) if by_step[k].size == dim]
    return np.array(rows) if rows else np.zeros((0, dim))


def fault_line(entry: Mapping[str, Any], *, update: bool = False) -> tuple[foxglove.LogLevel, str, str]:
    """A fault entry of the supervisor's fault log as a ``/deepteams/log`` line: level, who, text.

    WARNING for a fault the run recovered from or is recovering from (``recovered_after_s``
    still null), ERROR when its action is not a restart (the agent was removed, the run failed).
    ``update``: the entry was logged before and has changed (e.g. its recovery time arrived).
    """
    def secs(name: str) -> str:
        v = entry.get(name)
        return f"{v * 1000:.0f} ms" if isinstance(v, int | float) and not isinstance(v, bool) else "-"

    action = str(entry.get("action", "?"))
    step = entry.get("step")
    where = f" at step {step}" if isinstance(step, int) and not isinstance(step, bool) else ""
    recovered = action in ("restarted", "rejoined", "resumed")
    level = foxglove.LogLevel.WARNING if recovered else foxglove.LogLevel.ERROR
    extra = {k: v for k, v in entry.items()
             if k not in ("kind", "who", "step", "detected_after_s", "recovered_after_s", "action")}
    tag = "[fault update]" if update else "[fault]"
    text = (f"{tag} {entry.get('kind', '?')} of {entry.get('who', '?')}{where}: {action}; detected "
            f"after {secs('detected_after_s')}, recovered after {secs('recovered_after_s')}")
    if extra:
        text += f" {json.dumps(extra, sort_keys=True, default=str)}"
    return level, "supervisor", text


def _who(sender: int) -> str:
    return {CLOUD: "cloud", SUPERVISOR: "supervisor"}.get(sender, f"agent/{sender}")


class Derived:
    """The latest state per agent and the trajectories so far; builds the derived messages."""

    def __init__(self, sc: Scenario | None, edges: list | None = None,
                 from_states: bool = False) -> None:
        self.sc = sc
        self.edges = [tuple(e) for e in edges] if edges else None  # the communication graph
        self.consensus = self.edges is not None  # only consensus runs have a graph
        # No cloud broadcast every step (consensus, predicted modes): draw scenes from states.
        self.from_states = from_states
        self.reported: dict[int, int] = defaultdict(int)
        self.rounds: dict[tuple[int, int], dict[int, np.ndarray]] = {}
        self.round0_mean: dict[int, np.ndarray] = {}
        self.latest: dict[int, np.ndarray] = {}
        self.slack: dict[int, float] = {}
        self.solve_ns: dict[int, int] = {}
        self.stage = 0  # stages 0..stage-1 have been costed
        self.cost = 0.0
        self.style = scene_style(sc)
        self.trailed: set[int] = set(trail_agents(sc.n, sc.attacked_agents)) if sc is not None \
            else set(range(TRAIL_AGENTS))
        self.paths: dict[int, dict[int, np.ndarray]] = defaultdict(dict)  # agent -> step -> pos
        self.com_path: dict[int, np.ndarray] = {}  # step -> drawn deep state
        if sc is not None:
            self.x = np.full((sc.T, sc.n, sc.d_x), np.nan)
            self.u = np.full((sc.T, sc.n, sc.d_u), np.nan)
            self.u[-1] = 0.0  # u_T = 0 is never sent

    def on_state(self, st: State) -> list[tuple[str, dict[str, Any]]]:
        i, k = st.sender, st.step
        self.latest[i] = np.asarray(st.x, dtype=float)
        if i in self.trailed and k >= 0 and self.latest[i].size:
            self.paths[i][k] = position(self.latest[i])
        self.slack[i] = st.slack
        self.solve_ns[i] = st.solve_ns
        sc = self.sc
        if sc is not None and 0 <= i < sc.n and 0 <= k < sc.T:
            self.x[k, i] = st.x
            if k >= 1:
                self.u[k - 1, i] = st.u_prev
        # A stage completes with the last state of the next step (or of the last step), which
        # may come after that step's Deep message.
        out = [(PLOT_COST_TOPIC, m) for m in self._costs()] if k >= self.stage else []
        if self.from_states and sc is not None and 0 <= k < sc.T:
            self.reported[k] += 1
            if self.reported[k] == sc.n:  # every state of step k: draw it with the true xbar
                alpha = sc.for_phase(sc.phase_index(k)).alpha
                xbar = alpha @ np.nan_to_num(self.x[k]) / sc.n
                d = Deep(CLOUD, k, 0, st.stamp_ns, xbar=tuple(xbar), s=tuple(sc.s[k]), live=sc.n)
                out.append((SCENE_TOPIC, self._scene(d, xbar, sc.s[k])))
                out.append((PLOT_DEEP_TOPIC, {"step": k, "xbar": xbar.tolist(),
                                              "s": sc.s[k].tolist(), "live": sc.n,
                                              "distance_to_target":
                                                  float(np.linalg.norm(xbar - sc.s[k]))}))
                out.append((PLOT_SOLVE_TOPIC, self._solve(k)))  # no Deep message to hang it on
        return out

    def on_round(self, r: Round) -> list[tuple[str, dict[str, Any]]]:
        """Consensus error after each complete round of a control step."""
        sc = self.sc
        if sc is None or r.step < 0 or r.round < 0:
            return []  # registration rounds average other quantities; round < 0: a rejoin request
        got = self.rounds.setdefault((r.step, r.round), {})
        got[r.sender] = np.asarray(r.z, dtype=float)
        if len(got) < sc.n:
            return []
        del self.rounds[(r.step, r.round)]
        z = np.array([got[i] for i in sorted(got)])
        if r.round == 0:  # z_0 = alpha_i x_i: its average is the deep state
            self.round0_mean[r.step] = z.mean(axis=0)
        mean = self.round0_mean.get(r.step)
        if mean is None or z.shape[1] != mean.size:
            return []
        err = float(np.max(np.linalg.norm(z - mean[None, :], axis=1)))
        return [(PLOT_CONSENSUS_TOPIC, {"step": r.step, "round": r.round, "max_error": err,
                                        "agents": len(got)})]

    def on_deep(self, d: Deep) -> list[tuple[str, dict[str, Any]]]:
        xbar, s = np.asarray(d.xbar, dtype=float), np.asarray(d.s, dtype=float)
        out: list[tuple[str, dict[str, Any]]] = []
        if xbar.size and s.size == xbar.size and not self.from_states:
            out.append((SCENE_TOPIC, self._scene(d, xbar, s)))
            out.append((PLOT_DEEP_TOPIC, {"step": d.step, "xbar": xbar.tolist(), "s": s.tolist(),
                                          "distance_to_target": float(np.linalg.norm(xbar - s)),
                                          "live": d.live}))
        if not self.from_states:  # else drawn with each step's last state
            out.append((PLOT_SOLVE_TOPIC, self._solve(d.step)))
        out.extend((PLOT_COST_TOPIC, m) for m in self._costs())
        return out

    def _solve(self, step: int) -> dict[str, Any]:
        solve = [v / 1e6 for v in self.solve_ns.values()]
        return {
            "step": step, "agents": len(self.latest),
            "max_slack": max(self.slack.values(), default=0.0),
            "mean_solve_ms": float(np.mean(solve)) if solve else 0.0,
            "max_solve_ms": max(solve, default=0.0),
        }

    def _scene(self, d: Deep, xbar: np.ndarray, s: np.ndarray) -> dict[str, Any]:
        sc = self.sc
        n = sc.n if sc is not None else max(self.latest, default=-1) + 1
        rows = []
        for i in range(n):
            v = self.latest.get(i)
            if v is None or v.size != xbar.size:
                v = sc.x0[i] if sc is not None else xbar
            rows.append(_position(v))
        attacked = [i for i in (sc.attacked_agents if sc is not None else ()) if i < n]
        agents = np.array(rows) if rows else np.zeros((0, _position(xbar).size))
        edges = [(i, j) for i, j in self.edges if i < n and j < n] if self.edges else None
        here = _position(xbar)
        if d.step >= 0:
            self.com_path[d.step] = here
        dim = agents.shape[1]
        trails = {i: _path(self.paths[i], dim) for i in sorted(self.trailed) if i < n and self.paths.get(i)}
        com = _path(self.com_path, dim) if self.com_path else None
        return foxglove.scene_update(max(d.stamp_ns, 0), WORLD_FRAME, agents, here, _position(s),
                                     attacked, edges, trails=trails, com_trail=com, style=self.style)

    def _costs(self) -> list[dict[str, Any]]:
        sc = self.sc
        out: list[dict[str, Any]] = []
        if sc is None:
            return out
        while self.stage < sc.T:
            k = self.stage
            if not (np.isfinite(self.x[k]).all() and np.isfinite(self.u[k]).all()):
                break
            one = sc.replace(s=sc.s[k:k + 1], qbar=sc.qbar[k:k + 1])
            c = float(step_costs(one, self.x[k:k + 1], self.u[k:k + 1])[0])
            self.cost += c
            out.append({"step": k, "stage_cost": c, "team_cost_so_far": self.cost})
            self.stage += 1
        return out
