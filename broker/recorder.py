"""The recorder: every sample of a run into one MCAP file, plus Foxglove channels derived from it.

Channels written
    ``<key>`` (one per Zenoh key expression, e.g. ``deepteams/<run>/agent/3/state``)
        The decoded message as JSON, under one schema per message type (``deepteams.wire.State``,
        ...; generated from the wire classes by :func:`wire_schema`; root object, nothing
        external). Log time = receive time, publish time = the sender's ``stamp_ns``, sequence =
        the message's ``seq``.
    ``<key>/raw``
        The exact msgpack payload beside it (``writer.RAW_SUFFIX``), same times and sequence.
        A sample that does not decode (or comes from the wrong sender) goes here only and is
        counted as malformed; it never stops the recorder.
    ``deepteams/<run>/alive/<i>``
        Liveliness changes, ``deepteams.Liveliness`` ``{"key", "alive"}``.
    Derived channels, topics starting with ``/`` (never a Zenoh key, never replayed):
        ``/deepteams/scene`` (``foxglove.SceneUpdate`` on every Deep message: a sphere per agent at
        its latest state, the deep state, the target s, the scenario's attacked agents in red),
        ``/deepteams/log`` (``foxglove.Log``: Event messages, malformed samples, the recorder's
        closing line), ``/deepteams/plot/deep_state``, ``/deepteams/plot/team_cost`` (needs the
        scenario) and ``/deepteams/plot/solve`` (slack and solve times).

Exact replay and analysis
    Both read the ``/raw`` channels, never the JSON: the payloads are the bytes the senders put.
    (JSON of finite float64 round-trips too, but a raw copy also keeps malformed samples and
    needs no second decoder.)

What describes the run
    Metadata ``deepteams.run`` (run id, key root, wire version, the run's parameters as JSON),
    ``deepteams.scenario`` (name, overrides as JSON, the TOML text) plus the attachment
    ``scenario.toml``; at the end ``deepteams.recorder`` holds the closing report.
    :func:`scenario_from_metadata` rebuilds the Scenario from them.

Ready / finish protocol (how a supervisor drives it)
    1. Fork (no Zenoh session before the fork), call :func:`record` in the child.
    2. The child writes ``b"R"`` to ``ready_fd`` (and closes it) once its subscriptions are
       declared and the router answered a query sent after them (so it has processed them):
       from then on no sample is missed. Start the agents only after that byte.
    3. At the end of the run, first let the run's processes exit (each publishes its Report),
       then send SIGINT or SIGTERM to the recorder. It keeps receiving until every sender whose
       Report it has seen is complete (written >= the Report's ``per_key``) and nothing arrived
       for ``quiet_s``, or ``finish_timeout`` passed since the signal; a second signal cuts the
       wait short. It then finishes the MCAP file (summary, footer, fsync), writes
       ``report_path`` and exits 0. Wait for it for ``finish_timeout`` plus a few seconds.
    SIGKILL leaves every complete chunk readable: chunks close every 0.2 s under load and after
    50 ms without traffic, so a crash loses at most the last 0.2 s received; ``deepteams log
    recover`` rewrites such a file.
    If Zenoh cannot be opened (router down and ``wait_s`` = 0) it exits 1 without writing
    ``b"R"`` and removes the empty file.

Live view
    With ``foxglove_port`` the same JSON and derived channels are also served on the Foxglove
    WebSocket protocol (``foxglove-sdk``) on 127.0.0.1, for watching a run while it goes. It is
    best effort: messages logged before a client subscribed are not sent to it.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import signal
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from deepteams.broker import foxglove
from deepteams.broker.recording.writer import RAW_SCHEMA, RAW_SCHEMA_NAME, RAW_SUFFIX, LogWriter
from deepteams.common.bus import make_config
from deepteams.common.cost import step_costs
from deepteams.common.errors import ConfigError, LogError, ProtocolError
from deepteams.common.scenario import Scenario, load_text
from deepteams.common.wire import (
    CLOUD,
    SUPERVISOR,
    VERSION,
    Control,
    Deep,
    Event,
    Keys,
    Message,
    Params,
    Register,
    Report,
    Round,
    Shapes,
    State,
    decode,
)

__all__ = [
    "RecorderOptions",
    "Recorder",
    "LiveView",
    "record",
    "open_recording",
    "wire_schema",
    "wire_json",
    "schema_name",
    "key_kind",
    "scenario_from_metadata",
    "META_RUN",
    "META_SCENARIO",
    "META_REPORT",
    "SCENE_TOPIC",
    "LOG_TOPIC",
    "PLOT_DEEP_TOPIC",
    "PLOT_COST_TOPIC",
    "PLOT_SOLVE_TOPIC",
    "PLOT_CONSENSUS_TOPIC",
    "LIVELINESS_SCHEMA_NAME",
]

META_RUN = "deepteams.run"
META_SCENARIO = "deepteams.scenario"
META_REPORT = "deepteams.recorder"
SCENE_TOPIC = "/deepteams/scene"
LOG_TOPIC = "/deepteams/log"
PLOT_DEEP_TOPIC = "/deepteams/plot/deep_state"
PLOT_COST_TOPIC = "/deepteams/plot/team_cost"
PLOT_SOLVE_TOPIC = "/deepteams/plot/solve"
PLOT_CONSENSUS_TOPIC = "/deepteams/plot/consensus"
LIVELINESS_SCHEMA_NAME = "deepteams.Liveliness"
MODES = ("client", "peer", "router")
_MAX_MALFORMED_LOGS = 100  # foxglove.Log lines about malformed samples; the count goes on
_UINT32 = 2**32
_UINT64 = 2**64


@dataclass
class RecorderOptions:
    """What :func:`record` records, where to, and how it stops.

    ``scenario_text`` (the TOML), ``scenario_name`` and ``overrides`` (dotted keys as for
    ``load_text``, e.g. ``{"team.n": 6, "team.T": 30}``) describe the scenario; with them the
    log alone can be analyzed. ``params``: any JSON-able run parameters. ``wait_s``: in client
    mode, keep trying to reach the router this long (0: fail at once if it is not up).
    ``foxglove_port``: also serve the JSON and derived channels live on the Foxglove WebSocket
    protocol on 127.0.0.1 (0 picks a free port, printed with the ready line of the CLI).
    """

    run: str
    connect: list[str]
    out: Path
    scenario_text: str = ""
    params: dict = field(default_factory=dict)
    ready_fd: int | None = None
    report_path: Path | None = None
    quiet_s: float = 0.5
    finish_timeout: float = 10.0
    mode: str = "client"
    scenario_name: str = "scenario"
    overrides: dict = field(default_factory=dict)
    listen: list[str] = field(default_factory=list)
    wait_s: float = 0.0
    overwrite: bool = False
    foxglove_port: int | None = None


# --------------------------------------------------------------------------------------------
# Schemas and JSON of the wire messages

_HEADER_SCHEMA: dict[str, dict[str, Any]] = {
    "version": {"type": "integer", "description": "wire protocol version"},
    "sender": {"type": "integer", "description": "agent id; -1 the cloud server, -2 the supervisor"},
    "step": {"type": "integer", "description": "control step (0-based; -1 outside the steps)"},
    "seq": {"type": "integer", "description": "per-sender, per-key sequence number from 1"},
    "stamp_ns": {"type": "integer", "description": "sender's wall clock, ns since the epoch"},
}
_KIND_SCHEMA: dict[str, dict[str, Any]] = {
    "int": {"type": "integer"},
    "float": {"type": "number"},
    "str": {"type": "string"},
    "x": {"type": "array", "items": {"type": "number"}, "description": "d_x numbers"},
    "u": {"type": "array", "items": {"type": "number"}, "description": "d_u numbers"},
    "z": {"type": "array", "items": {"type": "number"}, "description": "consensus vector"},
    "xs": {"type": "array", "items": {"type": "number"}, "description": "rows of d_x numbers"},
    "floats": {"type": "array", "items": {"type": "number"}},
    "ints": {"type": "array", "items": {"type": "integer"}},
}


def schema_name(cls: type[Message]) -> str:
    """``deepteams.wire.<Type>``, the schema name of a message type's channels."""
    return f"deepteams.wire.{cls.__name__}"


def wire_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema of :func:`wire_json` of ``cls``: a root object, every field required.

    >>> s = wire_schema(State)
    >>> s["type"], s["properties"]["x"]["type"], s["properties"]["type"]["const"]
    ('object', 'array', 'State')
    """
    props: dict[str, Any] = {"type": {"type": "string", "const": cls.__name__,
                                      "description": "message type"}}
    props.update({name: dict(schema) for name, schema in _HEADER_SCHEMA.items()})
    for name, kind in cls.KINDS.items():
        # A kind this module does not know yet is documented, not constrained.
        props[name] = dict(_KIND_SCHEMA.get(kind, {"description": f"wire kind {kind!r}"}))
    doc = (cls.__doc__ or cls.__name__).strip().splitlines()[0]
    return {
        "title": schema_name(cls),
        "description": doc,
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


def wire_json(msg: Message) -> dict[str, Any]:
    """The message as a JSON object: type, version, header, then the body fields."""
    out: dict[str, Any] = {"type": type(msg).__name__, "version": VERSION, "sender": msg.sender,
                           "step": msg.step, "seq": msg.seq, "stamp_ns": msg.stamp_ns}
    for name in msg.KINDS:
        value = getattr(msg, name)
        out[name] = list(value) if isinstance(value, tuple) else value
    return out


def key_kind(keys: Keys, key: str) -> tuple[type[Message] | None, int | None]:
    """The message type a key carries and the sender it must come from.

    ``(None, None)`` for a key this version does not know (decoded without expectations);
    the sender is None where several may publish (``ctl/*``).
    """
    try:
        who = keys.sender_of(key)
    except ProtocolError:
        return None, None
    if who is None:
        return None, None
    if who == SUPERVISOR and key == keys.ctl(key.rsplit("/", 1)[-1]):
        return Control, None
    table: dict[str, type[Message]] = {
        keys.register(who): Register, keys.state(who): State, keys.round(who): Round,
        keys.report(who): Report, keys.event(who): Event, keys.params: Params, keys.deep: Deep,
    }
    cls = table.get(key)
    return (cls, who) if cls is not None else (None, None)


# --------------------------------------------------------------------------------------------
# Scenario metadata


def scenario_from_metadata(meta: Mapping[str, Mapping[str, str]]) -> Scenario | None:
    """The Scenario a log was recorded with, or None when the log carries no scenario."""
    rec = meta.get(META_SCENARIO)
    if not rec or not rec.get("toml"):
        return None
    try:
        overrides = json.loads(rec.get("overrides", "{}"))
    except ValueError as e:
        raise LogError(f"metadata {META_SCENARIO}: overrides are not JSON ({e})") from e
    return load_text(rec["toml"], name=rec.get("name", "scenario"), overrides=overrides)


def _metadata(opts: RecorderOptions, keys: Keys, started_ns: int) -> dict[str, dict[str, str]]:
    try:
        params = json.dumps(opts.params, sort_keys=True, default=str)
        overrides = json.dumps(opts.overrides, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise ConfigError("params", f"must be JSON-serializable: {e}") from e
    meta = {
        META_RUN: {
            "run": opts.run, "keys": keys.all, "wire_version": str(VERSION), "params": params,
            "started_ns": str(started_ns), "recorder": "deepteams.broker.recorder",
        }
    }
    if opts.scenario_text:
        meta[META_SCENARIO] = {"name": opts.scenario_name, "overrides": overrides,
                               "toml": opts.scenario_text}
    return meta


# --------------------------------------------------------------------------------------------
# Derived channels

_VEC = {"type": "array", "items": {"type": "number"}}
PLOT_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    PLOT_DEEP_TOPIC: ("deepteams.plot.DeepState", {
        "title": "deepteams.plot.DeepState",
        "description": "The broadcast deep state of one step and its distance to the target",
        "type": "object",
        "properties": {"step": {"type": "integer"}, "xbar": _VEC, "s": _VEC,
                       "distance_to_target": {"type": "number"}, "live": {"type": "integer"}},
        "required": ["step", "xbar", "s", "distance_to_target", "live"],
    }),
    PLOT_COST_TOPIC: ("deepteams.plot.TeamCost", {
        "title": "deepteams.plot.TeamCost",
        "description": "Stage cost c_t of a completed step and the team cost J_n so far",
        "type": "object",
        "properties": {"step": {"type": "integer"}, "stage_cost": {"type": "number"},
                       "team_cost_so_far": {"type": "number"}},
        "required": ["step", "stage_cost", "team_cost_so_far"],
    }),
    PLOT_SOLVE_TOPIC: ("deepteams.plot.Solve", {
        "title": "deepteams.plot.Solve",
        "description": "Over the agents' latest states: largest QP slack and solve times, ms",
        "type": "object",
        "properties": {"step": {"type": "integer"}, "agents": {"type": "integer"},
                       "max_slack": {"type": "number"}, "mean_solve_ms": {"type": "number"},
                       "max_solve_ms": {"type": "number"}},
        "required": ["step", "agents", "max_slack", "mean_solve_ms", "max_solve_ms"],
    }),
    PLOT_CONSENSUS_TOPIC: ("deepteams.plot.Consensus", {
        "title": "deepteams.plot.Consensus",
        "description": "Consensus mode: after each round of a step, the largest distance of an "
                       "agent's iterate to the deep state (the average of the round-0 values)",
        "type": "object",
        "properties": {"step": {"type": "integer"}, "round": {"type": "integer"},
                       "max_error": {"type": "number"}, "agents": {"type": "integer"}},
        "required": ["step", "round", "max_error", "agents"],
    }),
}
LIVELINESS_SCHEMA: dict[str, Any] = {
    "title": LIVELINESS_SCHEMA_NAME,
    "description": "A liveliness token appeared (alive) or disappeared",
    "type": "object",
    "properties": {"key": {"type": "string"}, "alive": {"type": "boolean"}},
    "required": ["key", "alive"],
}
_EVENT_LEVELS = {"straggled": foxglove.LogLevel.WARNING, "attack": foxglove.LogLevel.WARNING,
                 "left": foxglove.LogLevel.WARNING, "infeasible": foxglove.LogLevel.ERROR,
                 "failed": foxglove.LogLevel.ERROR}


def _position(v: np.ndarray) -> np.ndarray:
    """Where to draw a state: itself in 2-D or 3-D, (x, 0) in 1-D, the first two entries else."""
    if v.size == 1:
        return np.array([v[0], 0.0])
    return v if v.size in (2, 3) else v[:2]


def _who(sender: int) -> str:
    return {CLOUD: "cloud", SUPERVISOR: "supervisor"}.get(sender, f"agent/{sender}")


class _Derived:
    """The latest state per agent and the trajectories so far; builds the derived messages."""

    def __init__(self, sc: Scenario | None, edges: list | None = None,
                 from_states: bool = False) -> None:
        self.sc = sc
        self.edges = [tuple(e) for e in edges] if edges else None  # the communication graph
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
        if sc is not None:
            self.x = np.full((sc.T, sc.n, sc.d_x), np.nan)
            self.u = np.full((sc.T, sc.n, sc.d_u), np.nan)
            self.u[-1] = 0.0  # u_T = 0 is never sent

    def on_state(self, st: State) -> list[tuple[str, dict[str, Any]]]:
        i, k = st.sender, st.step
        self.latest[i] = np.asarray(st.x, dtype=float)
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
        return out

    def on_round(self, r: Round) -> list[tuple[str, dict[str, Any]]]:
        """Consensus error after each complete round of a control step."""
        sc = self.sc
        if sc is None or r.step < 0:
            return []  # registration rounds average other quantities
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
        solve = [v / 1e6 for v in self.solve_ns.values()]
        out.append((PLOT_SOLVE_TOPIC, {
            "step": d.step, "agents": len(self.latest),
            "max_slack": max(self.slack.values(), default=0.0),
            "mean_solve_ms": float(np.mean(solve)) if solve else 0.0,
            "max_solve_ms": max(solve, default=0.0),
        }))
        out.extend((PLOT_COST_TOPIC, m) for m in self._costs())
        return out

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
        return foxglove.scene_update(max(d.stamp_ns, 0), "world", agents, _position(xbar),
                                     _position(s), attacked, edges)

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


# --------------------------------------------------------------------------------------------
# The recorder proper (no Zenoh in here: it is fed samples)


class LiveView:
    """The recorder's JSON channels, served on the Foxglove WebSocket protocol (foxglove-sdk).

    Foxglove (app or web) connects to ``ws://127.0.0.1:<port>``; channels are advertised as
    they first carry a message. Raw channels are not served (Foxglove cannot use them).
    """

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        import foxglove as sdk  # the foxglove-sdk package, not deepteams.broker.foxglove

        self._sdk = sdk
        self._context = sdk.Context()
        self._server = sdk.start_server(name="deepteams", host=host, port=port, context=self._context)
        self.port: int = self._server.port
        self._channels: dict[str, Any] = {}

    def log(self, topic: str, name: str, schema: Mapping[str, Any], message: dict, log_time: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            data = json.dumps(schema, separators=(",", ":")).encode()
            channel = self._channels[topic] = self._sdk.Channel(
                topic, schema=self._sdk.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="json", context=self._context)
        channel.log(message, log_time=log_time)

    def stop(self) -> None:
        self._server.stop()


@dataclass
class _Channel:
    written: int = 0
    malformed: int = 0
    bytes: int = 0
    seqs: set[int] = field(default_factory=set)


class Recorder:
    """Decodes, writes, counts and derives; :func:`record` feeds it what Zenoh delivers."""

    def __init__(self, log: LogWriter, keys: Keys, sc: Scenario | None, *, started_ns: int = 0,
                 live: LiveView | None = None, edges: list | None = None,
                 from_states: bool = False) -> None:
        self.log = log
        self.live = live
        self.started_ns = started_ns
        self.keys = keys
        self.sc = sc
        self.shapes = Shapes(sc.d_x, sc.d_u, sc.n) if sc is not None else None
        self.channels: dict[str, _Channel] = defaultdict(_Channel)
        self.reports: dict[int, dict[str, int]] = {}
        self.published: dict[str, int] = {}
        self.senders: set[int] = set()
        self.malformed = 0
        self.bad_reports = 0
        self.liveliness = 0
        self.derived_written = 0
        self.derived_errors = 0
        self._topics: set[str] = set()
        self._schemas: dict[str, tuple[str, Mapping[str, Any]]] = {}
        self._live_seq: dict[str, int] = defaultdict(int)
        self._derived = _Derived(sc, edges, from_states)
        self._derived_schemas: dict[str, tuple[str, Mapping[str, Any]]] = {
            SCENE_TOPIC: (foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE)),
            LOG_TOPIC: (foxglove.LOG, foxglove.json_schema(foxglove.LOG)),
            **PLOT_SCHEMAS,
        }
        self._derived_seq: dict[str, int] = defaultdict(int)

    # -- writing
    def _ensure(self, topic: str, name: str, schema: Mapping[str, Any]) -> None:
        if topic not in self._topics:
            self.log.channel(topic, name, schema)
            self._topics.add(topic)
            self._schemas[topic] = (name, schema)

    def _serve(self, topic: str, message: dict, log_time: int) -> None:
        if self.live is not None:
            name, schema = self._schemas[topic]
            self.live.log(topic, name, schema, message, log_time)

    def _write_derived(self, topic: str, name: str, schema: Mapping[str, Any], message: dict,
                       log_time: int, publish_time: int) -> None:
        self._ensure(topic, name, schema)
        self._derived_seq[topic] += 1
        self.log.write(topic, message, log_time_ns=log_time, publish_time_ns=publish_time,
                       sequence=self._derived_seq[topic] % _UINT32)
        self.derived_written += 1
        self._serve(topic, message, log_time)

    def _log_line(self, t_ns: int, stamp: int, level: foxglove.LogLevel, name: str, text: str) -> None:
        name_, schema = self._derived_schemas[LOG_TOPIC]
        self._write_derived(LOG_TOPIC, name_, schema, foxglove.log_message(stamp, level, name, text),
                            t_ns, stamp)

    # -- samples
    def on_sample(self, t_ns: int, key: str, payload: bytes) -> None:
        """One received sample; never raises for anything the sample contains."""
        ch = self.channels[key]
        ch.written += 1
        ch.bytes += len(payload)
        cls, sender = key_kind(self.keys, key)
        try:
            msg = decode(payload, self.shapes, expect=cls, sender=sender)
        except ProtocolError as exc:
            self._malformed(t_ns, key, payload, str(exc))
            return
        stamp = msg.stamp_ns if 0 <= msg.stamp_ns < _UINT64 else t_ns
        seq = msg.seq if 0 <= msg.seq < _UINT32 else 0
        js = wire_json(msg)
        try:
            if key not in self._topics:
                self._ensure(key, schema_name(type(msg)), wire_schema(type(msg)))
            self.log.write(key, js, log_time_ns=t_ns, publish_time_ns=stamp, sequence=seq, raw=payload)
        except LogError as exc:  # e.g. another message type on a key already seen
            self._malformed(t_ns, key, payload, str(exc))
            return
        self._serve(key, js, t_ns)
        ch.seqs.add(msg.seq)
        self.senders.add(msg.sender)
        self._derive(t_ns, key, msg)

    def _malformed(self, t_ns: int, key: str, payload: bytes, why: str) -> None:
        ch = self.channels[key]
        ch.malformed += 1
        self.malformed += 1
        raw_topic = key + RAW_SUFFIX
        self._ensure(raw_topic, RAW_SCHEMA_NAME, RAW_SCHEMA)
        data = {"encoding": "msgpack", "data": base64.b64encode(payload).decode("ascii")}
        self.log.write(raw_topic, data, log_time_ns=t_ns)
        if self.malformed <= _MAX_MALFORMED_LOGS:
            self._log_line(t_ns, t_ns, foxglove.LogLevel.WARNING, "recorder",
                           f"malformed sample on {key} ({len(payload)} bytes): {why}")

    def _derive(self, t_ns: int, key: str, msg: Message) -> None:
        try:
            if isinstance(msg, State | Deep | Round):
                if isinstance(msg, State):
                    made = self._derived.on_state(msg)
                elif isinstance(msg, Deep):
                    made = self._derived.on_deep(msg)
                else:
                    made = self._derived.on_round(msg)
                for topic, message in made:
                    name, schema = self._derived_schemas[topic]
                    self._write_derived(topic, name, schema, message, t_ns, max(msg.stamp_ns, 0))
            elif isinstance(msg, Event):
                level = _EVENT_LEVELS.get(msg.kind, foxglove.LogLevel.INFO)
                text = f"[{msg.kind}] step {msg.step}: {msg.text}" if msg.step >= 0 else \
                    f"[{msg.kind}] {msg.text}"
                self._log_line(t_ns, max(msg.stamp_ns, 0), level, _who(msg.sender), text)
            elif isinstance(msg, Report):
                self._on_report(msg)
        except (LogError, ValueError) as exc:  # a derived message that cannot be drawn
            self.derived_errors += 1
            if self.derived_errors <= _MAX_MALFORMED_LOGS:
                self._log_line(t_ns, t_ns, foxglove.LogLevel.WARNING, "recorder",
                               f"no derived output for {key}: {exc}")

    def _on_report(self, msg: Report) -> None:
        try:
            per_key = json.loads(msg.per_key)
            if not isinstance(per_key, dict) or not all(
                isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 0
                for k, v in per_key.items()
            ):
                raise ValueError("per_key must map keys to message counts")
        except ValueError:
            self.bad_reports += 1
            return
        self.reports[msg.sender] = per_key
        published: dict[str, int] = defaultdict(int)
        for counts in self.reports.values():
            for k, v in counts.items():
                published[k] += v
        self.published = dict(published)

    def on_liveliness(self, t_ns: int, key: str, alive: bool) -> None:
        self.liveliness += 1
        self._live_seq[key] += 1
        try:
            self._ensure(key, LIVELINESS_SCHEMA_NAME, LIVELINESS_SCHEMA)
            message = {"key": key, "alive": alive}
            self.log.write(key, message, log_time_ns=t_ns, sequence=self._live_seq[key] % _UINT32)
            self._serve(key, message, t_ns)
        except LogError:
            self.derived_errors += 1

    # -- the end
    def complete(self) -> bool:
        """Every sender whose Report arrived has all its messages in."""
        channels = self.channels
        return all(key in channels and channels[key].written >= p for key, p in self.published.items())

    def finish(self, **extra: Any) -> dict[str, Any]:
        """Close the recording: a last log line, the report as metadata, the MCAP footer."""
        ended = time.time_ns()
        report = self.report(file=str(self.log.path), started_ns=self.started_ns, ended_ns=ended, **extra)
        t = report["totals"]
        level = foxglove.LogLevel.INFO if report["complete"] else foxglove.LogLevel.WARNING
        self._log_line(ended, ended, level, "recorder",
                       f"recorded {t['written']} samples on {t['channels']} channels; {t['missing']} "
                       f"missing against the senders' reports, {t['malformed']} malformed")
        self.log.add_metadata(META_REPORT, {"report": json.dumps(report)})
        self.log.finish()
        return report

    def report(self, **extra: Any) -> dict[str, Any]:
        """Per channel: written, published (from the Reports; None without), missing, ..."""
        per_channel: dict[str, dict[str, Any]] = {}
        totals = {"written": 0, "published": 0, "missing": 0, "unreported": 0,
                  "malformed": self.malformed, "bytes": 0}
        for key in sorted(set(self.channels) | set(self.published)):
            ch = self.channels.get(key, _Channel())
            published = self.published.get(key)
            seq_gaps = (max(ch.seqs) - len(ch.seqs)) if ch.seqs else 0
            per_channel[key] = {
                "written": ch.written, "published": published,
                "missing": None if published is None else published - ch.written,
                "malformed": ch.malformed, "bytes": ch.bytes, "seq_gaps": seq_gaps,
            }
            totals["written"] += ch.written
            totals["bytes"] += ch.bytes
            if published is not None:
                totals["published"] += published
                totals["missing"] += max(published - ch.written, 0)
            else:
                totals["unreported"] += ch.written  # on keys no Report has counted (yet)
        unreported = sorted(self.senders - set(self.reports))
        return {
            "run": self.keys.run,
            "complete": totals["missing"] == 0 and not unreported,
            "totals": {**totals, "channels": len(per_channel), "liveliness": self.liveliness,
                       "derived": self.derived_written, "derived_errors": self.derived_errors,
                       "bad_reports": self.bad_reports, "mcap_messages": self.log.messages_written},
            "senders_reported": sorted(self.reports),
            "senders_unreported": unreported,
            **extra,
            "channels": per_channel,
        }


# --------------------------------------------------------------------------------------------
# The process


def _config(opts: RecorderOptions) -> zenoh.Config:
    conf = make_config(opts.mode, listen=opts.listen, connect=opts.connect)
    if opts.mode == "client" and opts.wait_s > 0:
        conf.insert_json5("connect/timeout_ms", str(int(opts.wait_s * 1000)))
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 10, "period_max_ms": 50, "period_increase_factor": 1.5}))
    return conf


def _check(opts: RecorderOptions) -> Keys:
    if opts.mode not in MODES:
        raise ConfigError("mode", f"expected one of {', '.join(MODES)}, found {opts.mode!r}")
    for name in ("quiet_s", "finish_timeout", "wait_s"):
        value = getattr(opts, name)
        if not value >= 0:
            raise ConfigError(name, f"expected seconds >= 0, found {value!r}")
    try:
        return Keys(opts.run)
    except ProtocolError as e:
        raise ConfigError("run", str(e)) from e


def record(opts: RecorderOptions, *, stop: threading.Event | None = None,
           on_ready: Callable[[Recorder], None] | None = None) -> int:
    """Record the run ``opts.run`` until SIGINT/SIGTERM (or ``stop``); returns the exit code.

    ``on_ready(recorder)`` is called once subscribed, right after ``b"R"`` went to ``ready_fd``.

    0: the file was finished (losses, if any, are in the report); 1: Zenoh could not be opened.
    ConfigError for invalid options or scenario, LogError if ``opts.out`` cannot be created.
    Signal handlers are installed only when called from the main thread.
    """
    _check(opts)
    if opts.mode == "client" and not opts.connect:
        raise ConfigError("connect", "client mode needs at least one router endpoint to connect to")
    stop = stop if stop is not None else threading.Event()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    signals = {"count": 0}

    def on_signal(signum: int, _frame: object) -> None:
        signals["count"] += 1
        stop.set()
        inbox.put(("wake", 0, "", b""))

    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _record(opts, stop, inbox, signals, on_ready)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _record(opts: RecorderOptions, stop: threading.Event, inbox: queue.SimpleQueue, signals: dict,
            on_ready: Callable[[Recorder], None] | None) -> int:
    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            inbox.put(("sample", time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def on_token(sample: zenoh.Sample) -> None:
        inbox.put(("alive", time.time_ns(), str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    rec = open_recording(opts)
    try:
        if opts.foxglove_port is not None:
            rec.live = LiveView(opts.foxglove_port)
        try:
            session_cm = zenoh.open(_config(opts))
        except zenoh.ZError as exc:
            print(f"deepteams record: cannot open Zenoh ({exc}); is the router at "
                  f"{', '.join(opts.connect) or '-'} up?", file=sys.stderr)
            rec.log.finish()
            rec.log.path.unlink(missing_ok=True)  # nothing recorded: leave no file in the way
            return 1
        with session_cm as session:
            keys = rec.keys
            subs = [session.declare_subscriber(keys.all, on_sample),
                    session.liveliness().declare_subscriber(keys.all_alive, on_token, history=True)]
            # A query answered by the router after the declarations: they are in place.
            for _reply in session.liveliness().get(keys.all_alive, timeout=5.0):
                pass
            _ready(opts)
            if on_ready is not None:
                on_ready(rec)
            drain = _loop(rec, inbox, stop, signals, opts)
            for sub in subs:
                sub.undeclare()
        while True:  # whatever the callbacks queued before the undeclarations
            try:
                _handle(rec, inbox.get_nowait())
            except queue.Empty:
                break
        report = rec.finish(**drain)
    finally:
        rec.log.finish()  # a no-op when finished above; else the file still gets its footer
        if rec.live is not None:
            rec.live.stop()
    if opts.report_path is not None:
        path = Path(opts.report_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(report, indent=1))
        tmp.replace(path)
    return 0


def open_recording(opts: RecorderOptions) -> Recorder:
    """A new MCAP file at ``opts.out`` with the run's metadata, and the Recorder writing to it.

    No Zenoh here: feed it with :meth:`Recorder.on_sample`, end with :meth:`Recorder.finish`.
    """
    keys = _check(opts)
    sc = (load_text(opts.scenario_text, name=opts.scenario_name, overrides=dict(opts.overrides))
          if opts.scenario_text else None)
    started = time.time_ns()
    meta = _metadata(opts, keys, started)
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log = LogWriter(out, overwrite=opts.overwrite)
    try:
        for name, data in meta.items():
            log.add_metadata(name, data)
        if opts.scenario_text:
            log.add_attachment("scenario.toml", "application/toml", opts.scenario_text.encode(), started)
    except BaseException:
        log.finish()
        raise
    return Recorder(log, keys, sc, started_ns=started, edges=opts.params.get("edges"),
                    from_states=opts.params.get("mode") in ("consensus", "predicted"))


def _ready(opts: RecorderOptions) -> None:
    if opts.ready_fd is None:
        return
    try:
        os.write(opts.ready_fd, b"R")
        os.close(opts.ready_fd)
    except OSError:
        # The parent that waits for b"R" is gone (it died): keep recording; its death signal
        # (SIGTERM) or a stop finishes the file as usual.
        pass


def _handle(rec: Recorder, item: tuple) -> bool:
    kind, t_ns, key, data = item
    if kind == "sample":
        rec.on_sample(t_ns, key, data)
    elif kind == "alive":
        rec.on_liveliness(t_ns, key, data)
    else:
        return False
    return True


UNREPORTED_WAIT_S = 2.0


def _loop(rec: Recorder, inbox: queue.SimpleQueue, stop: threading.Event, signals: dict,
          opts: RecorderOptions) -> dict[str, Any]:
    """Record until stopped, then drain: see the module docstring."""
    last_rx = time.monotonic()
    t_stop: float | None = None
    flushed = rec.log.messages_written
    while True:
        try:
            item = inbox.get(timeout=0.05)
        except queue.Empty:
            item = None
        now = time.monotonic()
        if item is not None and _handle(rec, item):
            last_rx = now
        elif rec.log.messages_written != flushed:
            # Idle for 50 ms: put what is buffered on disk, so a SIGKILL during a lull loses
            # nothing (under load the writer flushes every FLUSH_INTERVAL_S by itself).
            rec.log.flush()
            flushed = rec.log.messages_written
        if t_stop is None:
            if not stop.is_set():
                continue
            t_stop = now
        # Complete, and every sender heard from has reported (a Report still in flight gets up
        # to UNREPORTED_WAIT_S; a crashed sender never reports, so do not wait for it forever).
        done = rec.complete() and (not (rec.senders - set(rec.reports))
                                   or now - t_stop >= UNREPORTED_WAIT_S)
        if done and now - last_rx >= opts.quiet_s:
            return {"drain": "complete", "drain_s": now - t_stop}
        if now - t_stop >= opts.finish_timeout or signals["count"] >= 2:
            why = "timeout" if now - t_stop >= opts.finish_timeout else "second signal"
            return {"drain": why if not done else "complete, not quiet", "drain_s": now - t_stop}

