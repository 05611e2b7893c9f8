"""The recorder proper: decodes, writes, counts and derives what it is fed (no Zenoh in here).

:func:`.opening.open_recording` creates the MCAP file with the run's metadata and returns the
:class:`Recorder` writing to it; :func:`.loop.record` feeds it from Zenoh. What the file holds is
described in :mod:`.layout`, the derived channels in :mod:`.channels`, the live view in
:mod:`.live`.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from deepteams.broker import foxglove
from deepteams.broker.recording import writer
from deepteams.broker.recording.batches import batch_rows, register_rows
from deepteams.broker.recording.channels import Derived, derived_schemas, event_line, fault_line
from deepteams.broker.recording.dedup import Seen
from deepteams.broker.recording.fastpath import state_decoder
from deepteams.broker.recording.layout import (
    LIVELINESS_SCHEMA,
    LIVELINESS_SCHEMA_NAME,
    LOG_TOPIC,
    META_REPORT,
    PLOT_CONSENSUS_TOPIC,
    TF_TOPIC,
    WORLD_FRAME,
    key_kind,
    raw_topic,
    schema_name,
    wire_json,
    wire_schema,
)
from deepteams.broker.recording.live import LiveView
from deepteams.broker.recording.writer import (
    RAW_SCHEMA,
    RAW_SCHEMA_NAME,
    ChannelLimitError,
    LogWriter,
    raw_json,
)
from deepteams.common.errors import ConfigError, LogError, ProtocolError
from deepteams.common.model.scenario import Scenario
from deepteams.common.wire import (
    Batch,
    BatchRegister,
    Deep,
    Event,
    Keys,
    Message,
    Report,
    Round,
    Shapes,
    State,
    decode,
    message_id,
    newer_report,
    report_counts,
)

__all__ = ["Recorder", "MIRROR_AGENTS"]

_MAX_MALFORMED_LOGS = 100  # foxglove.Log lines about malformed samples; the count goes on
_UINT32 = 2**32
_UINT64 = 2**64

_KIND_CACHE = 1 << 18  # keys whose type and sender are remembered (more: looked up each time)
_RESERVED = 64  # channels kept for the derived ones (about 10) when keys have used the rest

MIRROR_AGENTS = 2000
"""Up to this many agents every key of the run also gets its JSON channel (the message as JSON
for a viewer) and every liveliness token its channel; beyond, only the raw channels (which
replay, analysis and ``deepteams log`` read) and the derived scene and plots. Seven channels an
agent would pass an MCAP file's 65535 (:data:`.writer.MAX_CHANNELS`) at 9363 agents; a file of
10^4 agents has about 30000 raw channels."""


@dataclass
class _Channel:
    written: int = 0
    malformed: int = 0
    bytes: int = 0
    seqs: set[int] = field(default_factory=set)
    duplicates: int = 0
    earlier: int = 0  # of ``written``: in earlier segments


class Recorder:
    """Decodes, writes, counts and derives; :func:`.loop.record` feeds it what Zenoh delivers."""

    def __init__(self, log: LogWriter, keys: Keys, sc: Scenario | None, *, started_ns: int = 0,
                 live: LiveView | None = None, edges: list | None = None,
                 from_states: bool = False) -> None:
        self.log = log
        self._live: LiveView | None = None
        self.started_ns = started_ns
        self.keys = keys
        self.sc = sc
        self.shapes = Shapes(sc.d_x, sc.d_u) if sc is not None else None
        self._m: int | None = None  # the aggregate's rows, to check a batch's partial
        if sc is not None:
            from deepteams.common.structures import structure_of

            try:
                self._m = structure_of(sc).m
            except (ConfigError, ValueError):
                self._m = None
            else:  # the contributions' length known: States decode on the wire's fast path
                self.shapes = Shapes(sc.d_x, sc.d_u, self._m)
        self._kinds: dict[str, tuple] = {}  # key -> key_kind(key), for up to _KIND_CACHE keys
        # A State key recorded once on the fast path -> its channels' ids (JSON mirror or None,
        # raw): its next States go through _states (no live view: it serves each one).
        self._pairs: dict[str, tuple[int | None, int]] = {}
        self._fast = state_decoder(self.shapes)  # States on msgspec's path (.fastpath)
        self.channels: dict[str, _Channel] = defaultdict(_Channel)
        self.reports: dict[int, dict[str, int]] = {}
        self._report_ids: dict[int, tuple[int, int]] = {}  # sender -> its Report's (seq, stamp_ns)
        self.published: dict[str, int] = {}  # key -> messages on it, summed over the Reports
        self._listed: dict[str, int] = defaultdict(int)  # key -> how many Reports count it
        self.senders: set[int] = set()
        self.malformed = 0
        self.over_channel_limit = 0  # samples not written: the file had no channel left
        # Each key's JSON mirror and each token's channel only up to MIRROR_AGENTS agents.
        self.mirror = sc is None or sc.n <= MIRROR_AGENTS
        self.bad_reports = 0
        self.liveliness = 0
        self.derived_written = 0
        self.derived_errors = 0
        self._cost_lost_logged = False  # the log line saying the team cost stopped, once
        self._topics: set[str] = set()
        self._schemas: dict[str, tuple[str, Mapping[str, Any]]] = {}
        self._live_seq: dict[str, int] = defaultdict(int)
        self._derived = Derived(sc, edges, from_states)
        self._derived_schemas = derived_schemas()
        self._derived_seq: dict[str, int] = defaultdict(int)
        self._frame: dict[str, Any] | None = None
        self.seen = Seen()
        self.earlier: list[Path] = []  # the segments this one continues (see :meth:`seed`)
        self.earlier_messages = 0
        self.earlier_errors: list[str] = []
        self._faults: list[str] = []  # the fault entries logged so far, as JSON
        self.live = live

    # -- the live view
    @property
    def live(self) -> LiveView | None:
        return self._live

    @live.setter
    def live(self, view: LiveView | None) -> None:
        """Serve the channels on ``view`` too; every derived channel is announced at once."""
        self._live = view
        if view is None:
            return
        self._pairs.clear()  # every State served: one by one
        for topic, (name, schema) in self._derived_schemas.items():
            if topic == PLOT_CONSENSUS_TOPIC and not self._derived.consensus:
                continue
            view.announce(topic, name, schema)
        if self._frame is not None:
            view.log(TF_TOPIC, *self._derived_schemas[TF_TOPIC], self._frame, self.started_ns)

    # -- writing
    def _ensure(self, topic: str, name: str, schema: Mapping[str, Any], *, of_key: bool = False) -> None:
        """The channel ``topic``; ``of_key``: a run key's (raw, JSON or token) channel, refused
        (ChannelLimitError) once only :data:`_RESERVED` channels are left, so the derived
        channels (the log saying so among them) always have theirs."""
        if topic not in self._topics:
            if of_key and self.log.channel_count >= writer.MAX_CHANNELS - _RESERVED:
                raise ChannelLimitError(
                    f"{topic}: this file already has {self.log.channel_count} channels, the most "
                    f"an MCAP file can hold (its channel ids are 16-bit) less {_RESERVED} kept for "
                    "the derived channels")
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

    def start_frame(self, t_ns: int) -> None:
        """The static ``world`` frame, the recording's first message (viewers find it at once)."""
        self._frame = foxglove.frame_transform(t_ns, WORLD_FRAME, "swarm")
        name, schema = self._derived_schemas[TF_TOPIC]
        self._write_derived(TF_TOPIC, name, schema, self._frame, t_ns, t_ns)

    def _log_line(self, t_ns: int, stamp: int, level: foxglove.LogLevel, name: str, text: str) -> None:
        name_, schema = self._derived_schemas[LOG_TOPIC]
        self._write_derived(LOG_TOPIC, name_, schema, foxglove.log_message(stamp, level, name, text),
                            t_ns, stamp)

    # -- samples
    def on_samples(self, items: list[tuple]) -> None:
        """Inbox items of samples, ``("sample", t_ns, key, payload, cached)``, in their order:
        each as :meth:`on_sample` does, the States of keys already recorded once on the fast
        path in runs (:meth:`_states`: the same outcome, a third of the time)."""
        pairs, on_sample = self._pairs, self.on_sample
        run: list[tuple] = []
        for item in items:
            if item[2] in pairs:
                run.append(item)
                continue
            if run:
                self._states(run)
                run = []
            on_sample(item[1], item[2], item[3], item[4])
        if run:
            self._states(run)

    def _states(self, run: list[tuple]) -> None:
        """:meth:`on_sample` of States on keys in :attr:`_pairs`, inlined: decoded by msgspec
        (anything it refuses, or of another sender, goes to :meth:`on_sample`, which says why),
        deduplicated, counted, their JSON mirror and raw payload written in one
        :meth:`LogWriter.write_many` up to each step a State completes, and derived."""
        assert self._fast is not None
        decode, mirror = self._fast.decode, self._fast.mirror
        pairs, kinds, channels, senders = self._pairs, self._kinds, self.channels, self.senders
        seen = self.seen
        ids = seen._ids  # noqa: SLF001 - Seen.first_id, inlined
        on_state = self._derived.on_state
        dumps = orjson.dumps
        writes: list[tuple[int, int, bytes, int, int]] = []
        for _, t_ns, key, payload, cached in run:
            msg = decode(payload)
            if msg is None or msg.sender != kinds[key][1]:
                if writes:
                    self.log.write_many(writes)
                    writes = []
                self.on_sample(t_ns, key, payload, cached)
                continue
            ident = (key, msg.seq, msg.stamp_ns)
            old = ids.get(ident)
            ch = channels[key]
            if old is None:
                if cached:
                    ids[ident] = hash(payload)
            elif old == hash(payload):
                seen.duplicates += 1
                ch.duplicates += 1
                continue
            else:
                seen.conflicts += 1
            ch.written += 1
            ch.bytes += len(payload)
            stamp = msg.stamp_ns if 0 <= msg.stamp_ns < _UINT64 else t_ns
            seq = msg.seq if 0 <= msg.seq < _UINT32 else 0
            json_id, raw_id = pairs[key]
            if json_id is not None:
                writes.append((json_id, t_ns, dumps(mirror(msg)), stamp, seq))
            writes.append((raw_id, t_ns, raw_json(payload), stamp, seq))
            ch.seqs.add(msg.seq)
            senders.add(msg.sender)
            try:
                made = on_state(msg)
            except (LogError, ValueError) as exc:
                self._derive_failed(t_ns, key, exc)
                continue
            if made:  # the step's last State: what it completes, after it
                self.log.write_many(writes)
                writes = []
                try:
                    self._write_made(made, t_ns, max(msg.stamp_ns, 0))
                except (LogError, ValueError) as exc:
                    self._derive_failed(t_ns, key, exc)
        if writes:
            self.log.write_many(writes)

    def on_sample(self, t_ns: int, key: str, payload: bytes, cached: bool = False) -> None:
        """One received sample; never raises for anything the sample contains.

        ``cached``: it comes from a caching publisher (an advanced publisher's source info, a
        process cache's attachment, or a reply to the history query), which may send it again.
        A duplicate (:mod:`.dedup`) is counted on its channel and dropped.
        """
        ch = self.channels[key]
        kind = self._kinds.get(key)
        if kind is None:
            kind = key_kind(self.keys, key)
            if len(self._kinds) < _KIND_CACHE:
                self._kinds[key] = kind
        cls, sender = kind
        msg = None
        fast = self._fast if cls is State else None
        if fast is not None:  # the bulk of a run: its States, on msgspec's path (.fastpath)
            msg = fast.decode(payload)
            if msg is not None and msg.sender != sender:
                msg = None  # the wire's decoder says why
        if msg is None:
            fast = None
            try:  # decoded first: its header is the identity (one msgpack parse, not two)
                msg = decode(payload, self.shapes, expect=cls, sender=sender)
            except ProtocolError as exc:
                msg, why = None, str(exc)
        ident = message_id(payload) if msg is None else (msg.seq, msg.stamp_ns)
        if not self.seen.first_id(key, ident, payload, add=cached):
            ch.duplicates += 1
            return
        ch.written += 1
        ch.bytes += len(payload)
        if msg is None:
            self._malformed(t_ns, key, payload, why)
            return
        rows = None
        if isinstance(msg, Batch | BatchRegister):  # rows that fit its group, or malformed
            try:
                rows = self._group_rows(key, msg)
            except ProtocolError as exc:
                self._malformed(t_ns, key, payload, str(exc))
                return
        stamp = msg.stamp_ns if 0 <= msg.stamp_ns < _UINT64 else t_ns
        seq = msg.seq if 0 <= msg.seq < _UINT32 else 0
        js = (wire_json(msg) if fast is None else fast.mirror(msg)) if self.mirror else None
        mtype = State if fast is not None else type(msg)
        if js is not None and key in self._topics and self._schemas[key][0] != schema_name(mtype):
            # A key of no known type (decoded as any message) or a token's: its JSON channel
            # holds another type, whose schema this one would break.
            self._malformed(t_ns, key, payload, f"a {mtype.__name__} message on a key whose "
                                                f"channel holds {self._schemas[key][0]}")
            return
        try:
            raw = raw_topic(key)
            if raw not in self._topics:
                self._ensure(raw, RAW_SCHEMA_NAME, RAW_SCHEMA, of_key=True)
            if js is not None:
                if key not in self._topics:
                    self._ensure(key, schema_name(mtype), wire_schema(mtype), of_key=True)
                # The JSON (finite: decoded) and the raw payload, in one append.
                self.log.write_json_pair(key, orjson.dumps(js), raw, raw_json(payload), t_ns, stamp, seq)
            else:
                self.log.write_json(raw, raw_json(payload), t_ns, stamp, seq)
        except ChannelLimitError as exc:  # not in the file: not written, and said so; still
            ch.written -= 1              # counted against its sender's Report and drawn
            ch.bytes -= len(payload)
            self._over_limit(t_ns, str(exc))
            if cls is not None:
                self.senders.add(msg.sender)
                self._derive(t_ns, key, msg, rows, fast is not None)
            return
        except LogError as exc:  # e.g. another message type on a key already seen
            self._malformed(t_ns, key, payload, str(exc))
            return
        if js is not None:
            self._serve(key, js, t_ns)
        if fast is not None and self._live is None and key in self._kinds and key not in self._pairs:
            # The key's channels exist: its next States go the fast way (.on_samples).
            self._pairs[key] = (self.log.channel_id(key) if js is not None else None,
                                self.log.channel_id(raw))
        ch.seqs.add(msg.seq)
        if cls is None:
            # A key this version does not know: kept (raw and JSON), never drawn, and not its
            # sender's (under access control any process may put below its own keys: a State
            # or Report there claiming another sender must not stand for that sender's).
            return
        self.senders.add(msg.sender)
        self._derive(t_ns, key, msg, rows, fast is not None)

    def _group_rows(self, key: str, msg: Batch | BatchRegister) -> Any:
        """A group's message taken apart (.batches); ProtocolError if it does not fit its key."""
        sc = self.sc
        if isinstance(msg, Batch):
            return batch_rows(self.keys, key, msg, sc.d_x if sc else None, sc.d_u if sc else None,
                              self._m)
        return register_rows(self.keys, key, msg, self._m, sc.d_x if sc else None)

    def seed(self, paths: list[Path] | None = None) -> None:
        """Take in what the earlier segments hold (default :attr:`earlier`), without writing it.

        Their messages count as written (for ``complete`` and the report, so a restarted
        recorder's report covers the whole run), their identities as seen (so the copies the
        publishers' caches send again are dropped), their Reports as received. A segment that
        cannot be read is listed in the report's ``earlier.errors``.
        """
        from deepteams.broker.replay import iter_raw  # replay reads segments; no Zenoh session

        paths = self.earlier if paths is None else paths
        for path in paths:
            try:
                for s in iter_raw(path):
                    if s.payload is not None:
                        self._seed_one(s.key, s.payload)
            except (LogError, OSError, ConfigError) as exc:
                self.earlier_errors.append(f"{path}: {exc}")

    def _seed_one(self, key: str, payload: bytes) -> None:
        ch = self.channels[key]
        if not self.seen.first(key, payload):
            ch.duplicates += 1
            return
        ch.written += 1
        ch.earlier += 1
        ch.bytes += len(payload)
        self.earlier_messages += 1
        cls, sender = key_kind(self.keys, key)
        try:
            msg = decode(payload, self.shapes, expect=cls, sender=sender)
        except ProtocolError:
            ch.malformed += 1
            self.malformed += 1
            return
        if isinstance(msg, Batch | BatchRegister):
            try:
                self._group_rows(key, msg)
            except ProtocolError:
                ch.malformed += 1
                self.malformed += 1
                return
        ch.seqs.add(msg.seq)
        if cls is None:  # a key this version does not know: not its sender's (on_sample)
            return
        self.senders.add(msg.sender)
        if isinstance(msg, Report):
            self._on_report(msg)

    def on_faults(self, t_ns: int, entries: list) -> int:
        """Log each fault entry (the supervisor's fault log) that is new or changed since the last
        call as a ``foxglove.Log`` line; returns how many were logged."""
        logged = 0
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict):
                continue
            text = json.dumps(entry, sort_keys=True, default=str)
            if i < len(self._faults) and self._faults[i] == text:
                continue
            update = i < len(self._faults)
            if update:
                self._faults[i] = text
            else:
                self._faults.extend([""] * (i - len(self._faults)) + [text])
            level, who, line = fault_line(entry, update=update)
            self._log_line(t_ns, t_ns, level, who, line)
            logged += 1
        return logged

    def _over_limit(self, t_ns: int, why: str) -> None:
        self.over_channel_limit += 1
        if self.over_channel_limit == 1:
            self._log_line(t_ns, t_ns, foxglove.LogLevel.ERROR, "recorder", f"not recorded: {why}")

    def _malformed(self, t_ns: int, key: str, payload: bytes, why: str) -> None:
        ch = self.channels[key]
        ch.malformed += 1
        self.malformed += 1
        try:
            self._write_raw(t_ns, key, payload, t_ns, 0)
        except ChannelLimitError as exc:
            self._over_limit(t_ns, str(exc))
            return
        if self.malformed <= _MAX_MALFORMED_LOGS:
            self._log_line(t_ns, t_ns, foxglove.LogLevel.WARNING, "recorder",
                           f"malformed sample on {key} ({len(payload)} bytes): {why}")

    def _write_raw(self, t_ns: int, key: str, payload: bytes, publish_ns: int, seq: int) -> None:
        """The exact payload on ``raw/<key>`` (same times and sequence as its JSON)."""
        topic = raw_topic(key)
        if topic not in self._topics:
            self._ensure(topic, RAW_SCHEMA_NAME, RAW_SCHEMA, of_key=True)
        self.log.write_json(topic, raw_json(payload), t_ns, publish_ns, seq)

    def _derive(self, t_ns: int, key: str, msg: Message, rows: Any = None, state: bool = False) -> None:
        try:
            if state or isinstance(msg, State | Deep | Round | Batch):
                if state or isinstance(msg, State):
                    made = self._derived.on_state(msg)
                elif isinstance(msg, Batch):
                    made = self._derived.on_batch(rows, msg.slack, msg.solve_ns, msg.stamp_ns)
                elif isinstance(msg, Deep):
                    made = self._derived.on_deep(msg)
                else:
                    made = self._derived.on_round(msg)
                self._write_made(made, t_ns, max(msg.stamp_ns, 0))
            elif isinstance(msg, Event):
                level, who, text = event_line(msg)
                self._log_line(t_ns, max(msg.stamp_ns, 0), level, who, text)
            elif isinstance(msg, Report):
                self._on_report(msg)
        except (LogError, ValueError) as exc:  # a derived message that cannot be drawn
            self._derive_failed(t_ns, key, exc)

    def _derive_failed(self, t_ns: int, key: str, exc: Exception) -> None:
        self.derived_errors += 1
        if self.derived_errors <= _MAX_MALFORMED_LOGS:
            self._log_line(t_ns, t_ns, foxglove.LogLevel.WARNING, "recorder",
                           f"no derived output for {key}: {exc}")

    def _write_made(self, made: list, t_ns: int, stamp: int) -> None:
        """The derived messages a sample completes, each on its own: one that cannot be written
        (a value JSON cannot hold) costs that one, not the scenes and plots after it."""
        for topic, message in made:
            name, schema = self._derived_schemas[topic]
            try:
                self._write_derived(topic, name, schema, message, t_ns, stamp)
            except (LogError, ValueError) as exc:
                self._derive_failed(t_ns, topic, exc)
        lost = self._derived.cost_lost_at
        if lost is not None and not self._cost_lost_logged:
            self._cost_lost_logged = True
            self._log_line(t_ns, t_ns, foxglove.LogLevel.WARNING, "recorder",
                           f"the team cost is not finite from step {lost} on (states too large for "
                           "it): not plotted from there")

    def flush_derived(self, t_ns: int) -> None:
        """Derive what the States queued so far complete (:meth:`.channels.Derived.flush`)."""
        try:
            self._write_made(self._derived.flush(final=True), t_ns, t_ns)
        except (LogError, ValueError) as exc:
            self.derived_errors += 1
            self._log_line(t_ns, t_ns, foxglove.LogLevel.WARNING, "recorder", f"no derived output: {exc}")

    def _on_report(self, msg: Report) -> None:
        per_key = report_counts(msg)
        if per_key is None:
            self.bad_reports += 1
            return
        if not newer_report(msg, self._report_ids):
            return
        # The sums over all Reports, kept up to date with this one's counts (a repeated Report
        # replaces its sender's earlier one): O(its keys), not O(all Reports) per Report, which
        # made the 10^4 closing Reports of a grouped run take the recorder minutes.
        published, listed = self.published, self._listed
        for k, v in self.reports.get(msg.sender, {}).items():
            published[k] -= v
            listed[k] -= 1
            if not listed[k]:  # no Report counts this key any more
                del published[k], listed[k]
        for k, v in per_key.items():
            published[k] = published.get(k, 0) + v
            listed[k] += 1
        self.reports[msg.sender] = per_key

    def on_liveliness(self, t_ns: int, key: str, alive: bool) -> None:
        self.liveliness += 1
        if not self.mirror:
            return  # counted; a channel per agent's token only where keys are mirrored
        self._live_seq[key] += 1
        try:
            self._ensure(key, LIVELINESS_SCHEMA_NAME, LIVELINESS_SCHEMA, of_key=True)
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
        self.flush_derived(time.time_ns())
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
                  "malformed": self.malformed, "bytes": 0, "duplicates": self.seen.duplicates,
                  "conflicts": self.seen.conflicts}
        for key in sorted(set(self.channels) | set(self.published)):
            ch = self.channels.get(key, _Channel())
            published = self.published.get(key)
            seq_gaps = (max(ch.seqs) - len(ch.seqs)) if ch.seqs else 0
            per_channel[key] = {
                "written": ch.written, "published": published,
                "missing": None if published is None else published - ch.written,
                "malformed": ch.malformed, "bytes": ch.bytes, "seq_gaps": seq_gaps,
                "duplicates": ch.duplicates, "earlier": ch.earlier,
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
                       "bad_reports": self.bad_reports, "mcap_messages": self.log.messages_written,
                       "over_channel_limit": self.over_channel_limit},
            "mirrored": self.mirror,
            "senders_reported": sorted(self.reports),
            "senders_unreported": unreported,
            # ``written`` counts the earlier segments' messages too (those it continues)
            "earlier": {"segments": [str(p) for p in self.earlier], "messages": self.earlier_messages,
                        "errors": self.earlier_errors},
            **extra,
            "channels": per_channel,
        }
