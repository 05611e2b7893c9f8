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
import math
import time
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from deepteams.broker import foxglove
from deepteams.broker.recording.batches import BatchRows
from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    PLOT_CONSENSUS_TOPIC,
    PLOT_COST_TOPIC,
    PLOT_DEEP_TOPIC,
    PLOT_SCHEMAS,
    PLOT_SOLVE_TOPIC,
    SCENE_TOPIC,
    SWARM_TOPIC,
    TF_TOPIC,
    TRAILS_TOPIC,
    WORLD_FRAME,
)
from deepteams.common.model.cost import stage_cost
from deepteams.common.model.scenario import Scenario
from deepteams.common.wire import CLOUD, SUPERVISOR, Deep, Event, Round, State

__all__ = ["Derived", "derived_schemas", "event_line", "fault_line", "position", "trail_agents",
           "scene_style", "TRAIL_AGENTS", "TRAIL_POINTS", "TRAIL_PERIOD_S", "trail_steps", "positions"]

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
        SWARM_TOPIC: (foxglove.POINT_CLOUD, foxglove.json_schema(foxglove.POINT_CLOUD)),
        TRAILS_TOPIC: (foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE)),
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


MAX_AGENTS_UNSCENARIOED = 1 << 20
"""Agents drawn by a recording without a scenario (ids 0.. this - 1): its tables grow with the
ids seen, and a hostile id must not ask for terabytes."""
OVERTAKEN_BY, OVERTAKEN_WITHIN = 2, 4
"""A step's scene is drawn once its States are in, or once the next step's Deep came, or the
Deeps of OVERTAKEN_BY of the OVERTAKEN_WITHIN steps after that one (the server moved on without
them: stragglers, a lost State; lost Deeps hold a scene a few steps, not to the end). The
server broadcasts step k + 1 only after step k: Deeps further ahead, which anyone may put
without access control, overtake only the steps just before them (any later step's drew every
scene at its Deep: one of step T - 1, first, drew each with the step before's states)."""

TRAIL_PERIOD_S = 0.5
"""The trails (``/deepteams/trails``) are drawn again at most this often (wall time), and at a
run's last step: a trail update is hundreds of points per agent trailed, the swarm's cloud one
packed array, so the scene of every step stays cheap while the paths lag by at most this."""


def positions(rows: np.ndarray) -> np.ndarray:
    """:func:`position` of every row of ``rows`` (k, d) at once: (k, 2) or (k, 3)."""
    rows = np.asarray(rows, dtype=float)
    d = rows.shape[1]
    if d == 1:
        return np.column_stack([rows[:, 0], np.zeros(len(rows))])
    return rows if d in (2, 3) else rows[:, :2]


class Derived:
    """The latest state per agent (arrays, one row an agent: a group's batch is one slice) and
    the trajectories so far; builds the derived messages."""

    def __init__(self, sc: Scenario | None, edges: list | None = None,
                 from_states: bool = False, *, trail_period_s: float = TRAIL_PERIOD_S) -> None:
        self.sc = sc
        self.edges = [tuple(e) for e in edges] if edges else None  # the communication graph
        self.consensus = self.edges is not None  # only consensus runs have a graph
        # No cloud broadcast every step (consensus, predicted modes): draw scenes from states.
        self.from_states = from_states
        self.trail_period_s = trail_period_s
        self._trails_drawn = -float("inf")  # monotonic time of the last trail update
        self.reported: dict[int, int] = defaultdict(int)
        self.rounds: dict[tuple[int, int], dict[int, np.ndarray]] = {}
        self.round0_mean: dict[int, np.ndarray] = {}
        n = sc.n if sc is not None else 0
        self._d: int | None = sc.d_x if sc is not None else None
        self._latest = np.full((n, self._d or 0), np.nan)  # agent -> its latest state
        self._slack = np.full(n, np.nan)
        self._solve = np.full(n, np.nan)  # ns
        self._pending: list[State] = []  # States not taken in yet (:meth:`flush`)
        self._scenes_due: dict[int, tuple[Deep, np.ndarray, np.ndarray]] = {}  # step -> its Deep
        self._deep_seen = np.zeros(sc.T + 6 if sc is not None else 0, dtype=bool)  # steps whose Deep came
        self._count: dict[int, int] = {}  # step -> States received
        self._n_full = sc.n if sc is not None else 1 << 62  # a step this full: flush
        self.stage = 0  # stages 0..stage-1 have been costed
        self.cost = 0.0
        self.cost_lost_at: int | None = None  # the first stage whose cost is not finite
        self._phases: list[Scenario] | None = None  # sc.for_phase(p) of each phase, made at the first cost
        self.style = scene_style(sc)
        self.trailed: set[int] = set(trail_agents(sc.n, sc.attacked_agents)) if sc is not None \
            else set(range(TRAIL_AGENTS))
        self._trail_mask = np.zeros(max(self.trailed, default=-1) + 1, dtype=bool)  # agent -> trailed
        self._trail_mask[sorted(self.trailed)] = True
        self.paths: dict[int, dict[int, np.ndarray]] = defaultdict(dict)  # agent -> step -> pos
        self.com_path: dict[int, np.ndarray] = {}  # step -> drawn deep state
        self._colors: np.ndarray | None = None
        if sc is not None:
            self.x = np.full((sc.T, sc.n, sc.d_x), np.nan)
            self.u = np.full((sc.T, sc.n, sc.d_u), np.nan)
            self.u[-1] = 0.0  # u_T = 0 is never sent
            self._have_x = np.zeros((sc.T, sc.n), dtype=bool)
            self._have_u = np.zeros((sc.T, sc.n), dtype=bool)
            self._have_u[-1] = True
            self._nx = np.zeros(sc.T, dtype=int)
            self._nu = np.zeros(sc.T, dtype=int)
            self._nu[-1] = sc.n

    @property
    def latest(self) -> dict[int, np.ndarray]:
        """The latest state of every agent heard from (a view for tests and tools)."""
        seen = np.flatnonzero(np.isfinite(self._latest).all(axis=1)) if self._latest.size else []
        return {int(i): self._latest[i] for i in seen}

    def _grow(self, end: int, d: int) -> None:
        """Room for agents up to ``end`` (no scenario: the table grows with the ids seen)."""
        if self._d is None:
            self._d = d
            self._latest = np.full((self._latest.shape[0], d), np.nan)
        if end > self._latest.shape[0]:
            if self.sc is not None:
                raise ValueError(f"agents up to {end - 1}: the scenario has {self.sc.n}")
            if end > MAX_AGENTS_UNSCENARIOED:  # an id of 2**40 asked for 16 TiB (MemoryError)
                raise ValueError(f"agent {end - 1}: without a scenario, agents 0.."
                                 f"{MAX_AGENTS_UNSCENARIOED - 1} are drawn")
            cap = min(max(end, 2 * self._latest.shape[0]), MAX_AGENTS_UNSCENARIOED)
            grown = np.full((cap, self._d), np.nan)
            grown[:self._latest.shape[0]] = self._latest
            self._latest = grown
            self._slack = np.concatenate([self._slack, np.full(cap - len(self._slack), np.nan)])
            self._solve = np.concatenate([self._solve, np.full(cap - len(self._solve), np.nan)])

    def on_state(self, st: State) -> list[tuple[str, dict[str, Any]]]:
        """A State: queued (the hot path: one append), taken in with the others of its step by
        :meth:`flush` (at the next Deep or batch, or once a step has as many States as agents)."""
        self._pending.append(st)
        k = st.step
        got = self._count[k] = self._count.get(k, 0) + 1
        # A step's last state (as many as agents), or one more of a step whose scene waits.
        if got == self._n_full or (got > self._n_full and k in self._scenes_due):
            return self.flush()
        return []

    def on_batch(self, rows: BatchRows, slack: float, solve_ns: int,
                 stamp_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """A group's batch (:func:`.batches.batch_rows`): its agents' rows in one go; the
        group's slack for each, its solve time shared evenly."""
        out = self.flush()
        return out + self._rows(rows.step, rows.first, rows.x, rows.u_prev, slack,
                                solve_ns / max(rows.count, 1), stamp_ns)

    def flush(self, final: bool = False) -> list[tuple[str, dict[str, Any]]]:
        """Take in the queued States, a step's at a time (vectorized); what they complete.
        ``final``: the recording ends, so draw the scenes still waiting for states too."""
        pending, self._pending = self._pending, []
        out: list[tuple[str, dict[str, Any]]] = []
        if not pending:
            return out + (self._due(final=True) if final and self._scenes_due else [])
        if final:
            return self._take(pending) + self._due(final=True)
        return self._take(pending)

    def _take(self, pending: list[State]) -> list[tuple[str, dict[str, Any]]]:
        out: list[tuple[str, dict[str, Any]]] = []
        width = {len(st.x) for st in pending}
        uwidth = {len(st.u_prev) for st in pending}
        if len(width) > 1 or len(uwidth) > 1:  # mixed sizes (no scenario to check them): one by one
            for st in pending:
                out += self._rows(st.step, st.sender, np.asarray(st.x, dtype=float)[None, :],
                                  np.asarray(st.u_prev, dtype=float)[None, :], st.slack,
                                  st.solve_ns, st.stamp_ns)
            return out
        by_step: dict[int, list[State]] = defaultdict(list)
        for st in pending:
            by_step[st.step].append(st)
        for k, group in by_step.items():
            ids = np.fromiter((st.sender for st in group), dtype=int, count=len(group))
            x = np.array([st.x for st in group], dtype=float).reshape(len(group), -1)
            u = np.array([st.u_prev for st in group], dtype=float).reshape(len(group), -1)
            slack = np.fromiter((st.slack for st in group), dtype=float, count=len(group))
            solve = np.fromiter((st.solve_ns for st in group), dtype=float, count=len(group))
            out += self._rows(k, ids, x, u, slack, solve, max(st.stamp_ns for st in group))
        return out

    def _rows(self, k: int, who: int | np.ndarray, x: np.ndarray, u_prev: np.ndarray,
              slack: float | np.ndarray, solve_ns: float | np.ndarray,
              stamp_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """Rows of step ``k``: agents ``who`` (an array of ids, or the first of a contiguous
        slice), their states x (count, d_x), actions u_prev (count, d_u), slack and solve
        times (one value or one each)."""
        count = x.shape[0]
        if not count:
            return []
        sc = self.sc
        if sc is not None and not 0 <= k < sc.T:
            return []  # a step outside the run: recorded, not drawn (nor its trails)
        at: slice | np.ndarray  # where the rows go: a slice for a contiguous range (a batch)
        drawn = sc.n if sc is not None else MAX_AGENTS_UNSCENARIOED  # ids 0..drawn - 1; others not
        if np.ndim(who) == 0:  # agents who .. who + count - 1; those outside the team are not drawn
            lo, hi = max(int(who), 0), min(int(who) + count, drawn)
            if lo >= hi:
                return []
            if (lo, hi) != (who, who + count):
                cut = slice(lo - int(who), hi - int(who))
                x, u_prev = x[cut], u_prev[cut]
                slack = slack[cut] if np.ndim(slack) else slack
                solve_ns = solve_ns[cut] if np.ndim(solve_ns) else solve_ns
            at, first, end = slice(lo, hi), lo, hi
        else:
            ids = np.asarray(who, dtype=int)
            ok = (ids >= 0) & (ids < drawn)
            if not ok.all():
                ids, x, u_prev = ids[ok], x[ok], u_prev[ok]
                slack = slack[ok] if np.ndim(slack) else slack
                solve_ns = solve_ns[ok] if np.ndim(solve_ns) else solve_ns
                if not ids.size:
                    return []
            at, first, end = ids, -1, int(ids.max()) + 1
        if sc is None or x.shape[1] == sc.d_x:
            self._grow(end, x.shape[1])
            if x.shape[1] == self._d:
                self._latest[at] = x
                if k >= 0 and self._d and len(self._trail_mask):
                    trailed = self._trail_mask
                    if first >= 0:
                        for j in np.flatnonzero(trailed[first:min(end, len(trailed))]):
                            self.paths[first + int(j)][k] = position(x[j])
                    else:
                        inside = np.flatnonzero(ids < len(trailed))
                        for j in inside[trailed[ids[inside]]]:
                            self.paths[int(ids[j])][k] = position(x[j])
            self._slack[at] = slack
            self._solve[at] = solve_ns
        out: list[tuple[str, dict[str, Any]]] = []
        if sc is None or not 0 <= k < sc.T or x.shape[1] != sc.d_x:
            return out
        self.x[k, at] = x
        before = self._nx[k]
        if first >= 0:  # a range holds each agent once: count the new ones before they are set
            self._nx[k] += x.shape[0] - np.count_nonzero(self._have_x[k, at])
            self._have_x[k, at] = True
        else:
            self._have_x[k, at] = True
            self._nx[k] = np.count_nonzero(self._have_x[k])  # whatever repeats ids holds
        added = int(self._nx[k] - before)
        if k >= 1 and u_prev.shape[1] == sc.d_u:
            self.u[k - 1, at] = u_prev
            if first >= 0:
                self._nu[k - 1] += u_prev.shape[0] - np.count_nonzero(self._have_u[k - 1, at])
                self._have_u[k - 1, at] = True
            else:
                self._have_u[k - 1, at] = True
                self._nu[k - 1] = np.count_nonzero(self._have_u[k - 1])
        # A stage completes with the last state of the next step (or of the last step), which
        # may come after that step's Deep message.
        if k >= self.stage:
            out += [(PLOT_COST_TOPIC, m) for m in self._costs()]
        if self._scenes_due and added:
            out += self._due()
        if self.from_states and added:
            self.reported[k] += added
            if self.reported[k] == sc.n:  # every state of step k: draw it with the true xbar
                alpha = sc.for_phase(sc.phase_index(k)).alpha
                xbar = alpha @ self.x[k] / sc.n
                d = Deep(CLOUD, k, 0, stamp_ns, xbar=tuple(xbar), s=tuple(sc.s[k]), live=sc.n)
                out += self._scene(d, xbar, sc.s[k])
                out.append((PLOT_DEEP_TOPIC, {"step": k, "xbar": xbar.tolist(),
                                              "s": sc.s[k].tolist(), "live": sc.n,
                                              "distance_to_target":
                                                  float(np.linalg.norm(xbar - sc.s[k]))}))
                out.append((PLOT_SOLVE_TOPIC, self._solve_plot(k)))  # no Deep message to hang it on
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
        out = self.flush()
        if xbar.size and s.size == xbar.size and not self.from_states:
            if self.sc is not None and 0 <= d.step < self.sc.T:  # drawn once its states are in
                self._scenes_due[d.step] = (d, xbar, s)
                self._deep_seen[d.step] = True
                out += self._due()
            else:
                out += self._scene(d, xbar, s)
            out.append((PLOT_DEEP_TOPIC, {"step": d.step, "xbar": xbar.tolist(), "s": s.tolist(),
                                          "distance_to_target": float(np.linalg.norm(xbar - s)),
                                          "live": d.live}))
        if not self.from_states:  # else drawn with each step's last state
            out.append((PLOT_SOLVE_TOPIC, self._solve_plot(d.step)))
        out.extend((PLOT_COST_TOPIC, m) for m in self._costs())
        return out

    def _due(self, final: bool = False) -> list[tuple[str, dict[str, Any]]]:
        """The scenes of broadcast steps whose states are all in (or that the end, or a later
        step's broadcast overtook: the next step's, or two of the four after it,
        :data:`OVERTAKEN_BY`), in step order: a step's scene shows that step, even when its Deep
        message came before some of its states."""
        out: list[tuple[str, dict[str, Any]]] = []
        due, seen = self._scenes_due, self._deep_seen
        for k in sorted(due):
            if final or self._nx[k] >= self.sc.n or seen[k + 1] \
                    or seen[k + 2:k + 2 + OVERTAKEN_WITHIN].sum() >= OVERTAKEN_BY:
                out += self._scene(*due.pop(k))
            else:
                break
        return out

    def _solve_plot(self, step: int) -> dict[str, Any]:
        known = self._solve[np.isfinite(self._solve)] / 1e6
        slack = self._slack[np.isfinite(self._slack)]
        return {
            "step": step, "agents": int(known.size),
            "max_slack": float(slack.max()) if slack.size else 0.0,
            "mean_solve_ms": float(known.mean()) if known.size else 0.0,
            "max_solve_ms": float(known.max()) if known.size else 0.0,
        }

    def _scene(self, d: Deep, xbar: np.ndarray, s: np.ndarray) -> list[tuple[str, dict[str, Any]]]:
        """The swarm's cloud, the scene (rings, attacked agents, graph) and, at most every
        :attr:`trail_period_s` and at the last step, the trails."""
        sc = self.sc
        n = sc.n if sc is not None else int(np.flatnonzero(np.isfinite(self._latest[:, 0]))[-1]) + 1 \
            if self._latest.size and np.isfinite(self._latest[:, 0]).any() else 0
        if sc is not None:  # the step's own states; else the latest; else the start
            if self._d != xbar.size:
                rows = np.full((n, xbar.size), np.nan)
            elif 0 <= d.step < sc.T and self._have_x[d.step].all():
                rows = self.x[d.step]
            else:
                rows = self._latest[:n].copy()
                if 0 <= d.step < sc.T:
                    rows[self._have_x[d.step]] = self.x[d.step, self._have_x[d.step]]
            unknown = np.isnan(rows).any(axis=1)
            if unknown.any():
                rows = rows.copy()
                rows[unknown] = np.asarray(sc.x0, dtype=float)[unknown]
        elif self._d == xbar.size:
            rows = self._latest[:n].copy()
            rows[np.isnan(rows).any(axis=1)] = xbar
        else:
            rows = np.repeat(xbar[None, :], n, axis=0)
        attacked = [i for i in (sc.attacked_agents if sc is not None else ()) if i < n]
        agents = positions(rows) if n else np.zeros((0, _position(xbar).size))
        edges = [(i, j) for i, j in self.edges if i < n and j < n] if self.edges else None
        here = _position(xbar)
        if d.step >= 0:
            self.com_path[d.step] = here
        stamp = max(d.stamp_ns, 0)
        rgba = self._cloud_colors(n, attacked)
        out = [(SWARM_TOPIC, foxglove.point_cloud(stamp, WORLD_FRAME, agents, rgba=rgba)),
               (SCENE_TOPIC, foxglove.scene_update(stamp, WORLD_FRAME, agents, here, _position(s), attacked,
                                                   edges, style=self.style, spheres=attacked))]
        now = time.monotonic()
        last = sc is not None and d.step == sc.T - 1
        if last or now - self._trails_drawn >= self.trail_period_s:
            self._trails_drawn = now
            dim = agents.shape[1]
            trails = {i: _path(self.paths[i], dim) for i in sorted(self.trailed)
                      if i < n and self.paths.get(i)}
            com = _path(self.com_path, dim) if self.com_path else None
            out.append((TRAILS_TOPIC, foxglove.trail_update(stamp, WORLD_FRAME, n, dim, trails, com,
                                                            attacked, style=self.style)))
        return out

    def _cloud_colors(self, n: int, attacked: list[int]) -> np.ndarray:
        """The cloud's colors, packed (foxglove.pack_rgba) once for the run's n."""
        if self._colors is None or len(self._colors) != n:
            colors = np.tile(np.asarray(self.style.agent_color, dtype=float), (n, 1))
            colors[attacked] = self.style.attacked_color
            self._colors = foxglove.pack_rgba(colors)
        return self._colors

    def _costs(self) -> list[dict[str, Any]]:
        sc = self.sc
        out: list[dict[str, Any]] = []
        if sc is None:
            return out
        while self.stage < sc.T:
            k = self.stage
            if self._nx[k] < sc.n or self._nu[k] < sc.n:
                break
            if self._phases is None:
                self._phases = [sc.for_phase(p) for p in range(len(sc.phase_starts))]
            with np.errstate(over="ignore", invalid="ignore"):  # a state too large: not finite
                c = stage_cost(sc, k, self.x[k], self.u[k], self._phases)
            self.stage += 1
            if self.cost_lost_at is not None:
                continue
            if not math.isfinite(c) or not math.isfinite(self.cost + c):
                # States so large their cost overflows (finite, as decoded): the team cost is
                # not a number from here on, and is not plotted (JSON has no infinity).
                self.cost_lost_at = k
                continue
            self.cost += c
            out.append({"step": k, "stage_cost": c, "team_cost_so_far": self.cost})
        return out
