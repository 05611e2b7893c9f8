"""What a recording holds: its channels (topics, schemas, the JSON of wire messages) and metadata.

The recorder (:mod:`.recorder`) writes these; replay and analysis read them.

Channels written (in the order a viewer's topic list sorts them: ``/`` first, ``raw/`` last)
    Derived channels, topics starting with ``/`` (never a Zenoh key, never replayed): what a
    user opens. ``/deepteams/swarm`` (``foxglove.PointCloud`` on every Deep message: every
    agent at its latest state, one point each, the attacked ones red: one message whatever n
    is), ``/deepteams/scene`` (``foxglove.SceneUpdate`` with it: the deep state and the target
    s as rings, the scenario's attacked agents as red spheres, the consensus graph),
    ``/deepteams/trails`` (``foxglove.SceneUpdate``: the bounded trails of the paths so far, at
    most every :data:`.channels.TRAIL_PERIOD_S` of wall time and at the last step), ``/deepteams/tf``
    (``foxglove.FrameTransform``: the ``world`` frame, once, at the start of the recording),
    ``/deepteams/log`` (``foxglove.Log``: Event messages, malformed samples, the recorder's
    closing line), ``/deepteams/plot/deep_state``, ``/deepteams/plot/team_cost`` (needs the
    scenario), ``/deepteams/plot/solve`` (slack and solve times) and
    ``/deepteams/plot/consensus`` (consensus mode); built by :mod:`.channels`.
    ``<key>`` (one per Zenoh key expression, e.g. ``deepteams/<run>/agent/3/state``)
        The decoded message as JSON, under one schema per message type (``deepteams.wire.State``,
        ...; generated from the wire classes by :func:`wire_schema`; root object, nothing
        external). Log time = receive time, publish time = the sender's ``stamp_ns``, sequence =
        the message's ``seq``.
    ``deepteams/<run>/alive/<i>``
        Liveliness changes, ``deepteams.Liveliness`` ``{"key", "alive"}``.
    ``raw/<key>`` (:func:`raw_topic`)
        The exact msgpack payload of each sample on ``<key>`` (schema ``deepteams.RawPayload``),
        same times and sequence as its JSON. A sample that does not decode (or comes from the
        wrong sender) goes here only and is counted as malformed; it never stops the recorder.
        All raw channels share the prefix so that they sort after everything a user browses
        (files written before this layout have ``<key>/raw`` instead; :func:`raw_key` reads
        both).

Exact replay and analysis
    Both read the raw channels, never the JSON: the payloads are the bytes the senders put.
    (JSON of finite float64 round-trips too, but a raw copy also keeps malformed samples and
    needs no second decoder.)

What describes the run
    Metadata ``deepteams.run`` (run id, key root, wire version, the run's parameters as JSON),
    ``deepteams.scenario`` (name, overrides as JSON, the TOML text) plus the attachment
    ``scenario.toml``; at the end ``deepteams.recorder`` holds the closing report.
    :func:`scenario_from_metadata` rebuilds the Scenario from them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

from deepteams.common.errors import LogError, ProtocolError
from deepteams.common.model.scenario import Scenario, load_text
from deepteams.common.wire import (
    SUPERVISOR,
    VERSION,
    Batch,
    BatchRegister,
    Control,
    Deep,
    Event,
    Keys,
    Message,
    Params,
    Register,
    Report,
    Round,
    State,
)

__all__ = [
    "wire_schema",
    "wire_json",
    "schema_name",
    "key_kind",
    "scenario_from_metadata",
    "META_RUN",
    "META_SCENARIO",
    "SCENARIO_ATTACHMENT",
    "META_REPORT",
    "SCENE_TOPIC",
    "SWARM_TOPIC",
    "TRAILS_TOPIC",
    "LOG_TOPIC",
    "PLOT_DEEP_TOPIC",
    "PLOT_COST_TOPIC",
    "PLOT_SOLVE_TOPIC",
    "PLOT_CONSENSUS_TOPIC",
    "PLOT_SCHEMAS",
    "LIVELINESS_SCHEMA_NAME",
    "LIVELINESS_SCHEMA",
    "TF_TOPIC",
    "WORLD_FRAME",
    "RAW_PREFIX",
    "raw_topic",
    "raw_key",
]

META_RUN = "deepteams.run"
META_SCENARIO = "deepteams.scenario"
SCENARIO_ATTACHMENT = "scenario.toml"  # the scenario file, stored once: as this attachment
META_REPORT = "deepteams.recorder"
SCENE_TOPIC = "/deepteams/scene"
SWARM_TOPIC = "/deepteams/swarm"
TRAILS_TOPIC = "/deepteams/trails"
LOG_TOPIC = "/deepteams/log"
PLOT_DEEP_TOPIC = "/deepteams/plot/deep_state"
PLOT_COST_TOPIC = "/deepteams/plot/team_cost"
PLOT_SOLVE_TOPIC = "/deepteams/plot/solve"
PLOT_CONSENSUS_TOPIC = "/deepteams/plot/consensus"
TF_TOPIC = "/deepteams/tf"
WORLD_FRAME = "world"
LIVELINESS_SCHEMA_NAME = "deepteams.Liveliness"
RAW_PREFIX = "raw/"
_OLD_RAW_SUFFIX = "/raw"  # the raw channels of files written before RAW_PREFIX


def raw_topic(key: str) -> str:
    """The topic of the raw payloads received on ``key``: ``raw/<key>``.

    >>> raw_topic("deepteams/r1/agent/3/state")
    'raw/deepteams/r1/agent/3/state'
    """
    return RAW_PREFIX + key


def raw_key(topic: str) -> str | None:
    """The key whose payloads a raw channel holds (``raw/<key>``, or ``<key>/raw`` in files
    written before); None for a topic that is neither.

    >>> raw_key("raw/deepteams/r1/cloud/deep"), raw_key("deepteams/r1/cloud/deep/raw")
    ('deepteams/r1/cloud/deep', 'deepteams/r1/cloud/deep')
    """
    if topic.startswith(RAW_PREFIX):
        return topic[len(RAW_PREFIX):]
    if topic.endswith(_OLD_RAW_SUFFIX):
        return topic[: -len(_OLD_RAW_SUFFIX)]
    return None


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
    "rows": {"type": "array", "items": {"type": "number"},
             "description": "m rows of d_x numbers, row after row"},
    "floats": {"type": "array", "items": {"type": "number"}},
    "ints": {"type": "array", "items": {"type": "integer"}},
    "f64": {"type": "array", "items": {"type": "number"},
            "description": "a group's rows, row after row (packed float64 on the wire)"},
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
        # A kind this module does not know yet is documented, not constrained (a viewer then
        # reports "Unsupported type": every kind in common/wire/messages.py should be in _KIND_SCHEMA).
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
        if isinstance(value, tuple):
            value = list(value)
        elif hasattr(value, "tolist"):  # a group's packed rows ("f64")
            value = value.tolist()
        out[name] = value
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
    group = keys.group_of(key)
    if group is not None:
        table = {keys.batch(*group): Batch, keys.group_register(*group): BatchRegister,
                 keys.group_report(*group): Report}
    cls = table.get(key)
    return (cls, who) if cls is not None else (None, None)


# --------------------------------------------------------------------------------------------
# Scenario metadata


def scenario_from_metadata(meta: Mapping[str, Mapping[str, str]],
                           path: str | os.PathLike[str] | None = None) -> Scenario | None:
    """The Scenario a log was recorded with, or None when the log carries no scenario. Its TOML
    is the attachment ``scenario.toml`` of ``path`` (files before 0.2 held it in the metadata
    record too: either is read)."""
    rec = meta.get(META_SCENARIO)
    if not rec:
        return None
    if not rec.get("toml") and path is not None:
        from deepteams.broker.recording.reader import read_attachments

        got = [a for a in read_attachments(path) if a.name == rec.get("attachment", SCENARIO_ATTACHMENT)]
        if got:
            rec = {**rec, "toml": got[-1].data.decode("utf-8", errors="replace")}
    if not rec.get("toml"):
        return None
    try:
        overrides = json.loads(rec.get("overrides", "{}"))
    except ValueError as e:
        raise LogError(f"metadata {META_SCENARIO}: overrides are not JSON ({e})") from e
    return load_text(rec["toml"], name=rec.get("name", "scenario"), overrides=overrides)


# --------------------------------------------------------------------------------------------
# Derived channels (built by .channels) and liveliness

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
