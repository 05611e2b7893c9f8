"""Writing MCAP logs of JSON messages (read them with :mod:`.reader`).

Every channel carries JSON (message encoding ``json``) described by a JSON Schema (schema
encoding ``jsonschema``) whose root is an object, the form Foxglove reads natively.

Durability (chunk size and flushing)
    Messages are grouped in zstd-compressed chunks of at most ``CHUNK_SIZE`` = 1 MiB
    (uncompressed), and a chunk is also closed and handed to the operating system whenever
    ``FLUSH_INTERVAL_S`` = 0.2 s have passed since the last flush (checked on every write).
    A writer killed with SIGKILL therefore loses only the messages of the last 0.2 s before its
    last write (less if 1 MiB fill first); everything older is in complete chunks on disk.
    Chunks are compressed at zstd level ``ZSTD_LEVEL`` = 1, not mcap's default 3: half the
    time for 2 % more bytes on a recorder's chunks.
    ``finish()`` also fsyncs; periodic flushes do not, so a power cut may lose more.
    Compression is zstd when the ``zstandard`` module is importable (a dependency of ``mcap``),
    else none.

Raw payloads
    The recorder stores each sample's original msgpack bytes on a parallel channel ``raw/<key>``
    (deepteams.broker.recording.layout) with the same log time, publish time and sequence as its
    typed message, as a JSON object ``{"encoding": "msgpack", "data": "<base64>"}``
    (:func:`raw_message`) under schema ``deepteams.RawPayload``
    (``contentEncoding: base64``, which Foxglove decodes to bytes). Rejected alternatives:
    a ``raw_b64`` field inside the typed message pollutes the official ``foxglove.*`` messages;
    a channel with message encoding ``msgpack`` is smaller, but Foxglove has no msgpack decoder
    and flags such a channel as "Unsupported encoding msgpack" (an error in its problems list,
    although the other topics still play). The JSON form keeps every channel of the file
    decodable and every Foxglove-typed channel schema-pure, at a cost of about 4/3 in size
    before compression. ``decode_raw`` turns such a message back into the exact bytes.

Crashed writers
    A writer that dies leaves a file without summary and footer: :mod:`.reader` still reads
    every complete chunk of it and :func:`.recover.recover` rewrites it as a finished one.
"""

from __future__ import annotations

import base64
import binascii
import importlib.util
import json
import math
import os
import struct
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import orjson
from mcap import writer as _mcap_writer
from mcap.records import MessageIndex
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from deepteams.common.errors import LogError
from deepteams.version import __version__, provenance

__all__ = [
    "CHUNK_SIZE",
    "ZSTD_LEVEL",
    "FLUSH_INTERVAL_S",
    "RAW_SCHEMA_NAME",
    "RAW_SCHEMA",
    "LogWriter",
    "decode_raw",
    "raw_message",
    "raw_json",
    "compression",
]

CHUNK_SIZE = 1024 * 1024
"""Largest uncompressed chunk, bytes. A crash loses at most FLUSH_INTERVAL_S of messages
whatever it is (each flush closes the chunk); each chunk indexes every channel it holds, and
with 64 KiB chunks (about one step of a 100-agent run, 200 channels) those indexes and their
summary were a fifth of the recorder's time (issue 27)."""

ZSTD_LEVEL = 1
"""The chunks' zstd level (see the module's docstring)."""

FLUSH_INTERVAL_S = 0.2
"""Longest time, seconds, a written message waits in memory before reaching the OS."""

RAW_SCHEMA_NAME = "deepteams.RawPayload"
RAW_SCHEMA: dict[str, Any] = {
    "title": RAW_SCHEMA_NAME,
    "description": "The original wire payload of the message with the same log time, publish "
    "time and sequence on the topic without the /raw suffix",
    "type": "object",
    "properties": {
        "encoding": {"type": "string", "const": "msgpack", "description": "Payload encoding"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Payload bytes"},
    },
    "required": ["encoding", "data"],
}

# The header's library field: this writer, the version that wrote the file, and mcap's own.
_LIBRARY = f"deepteams.broker.recording.writer {__version__}; {LIBRARY_IDENTIFIER}"
# The run's metadata record also says which code wrote it: "version" and, if known, "commit".
_RUN_RECORD = "deepteams.run"
_UINT32 = 2**32
_UINT64 = 2**64


class _Zstd:
    """What mcap's writer calls as ``zstandard.compress``, at :data:`ZSTD_LEVEL` (its own call
    takes the library's default level, and the writer has no option for it); anything else is
    the ``zstandard`` module's. A compressor a call: they are not shared between threads."""

    def __init__(self, module: Any) -> None:
        self._module = module

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)

    def compress(self, data: bytes) -> bytes:
        return self._module.ZstdCompressor(level=ZSTD_LEVEL).compress(data)


if getattr(_mcap_writer, "zstandard", None) is not None and not isinstance(_mcap_writer.zstandard, _Zstd):
    _mcap_writer.zstandard = _Zstd(_mcap_writer.zstandard)


def compression() -> CompressionType:
    """zstd when the ``zstandard`` module is importable (a dependency of ``mcap``), else none."""
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    return CompressionType.NONE


# --------------------------------------------------------------------------------------------
# JSON


MAX_CHANNELS = 65535
"""Channels one file can hold: MCAP's channel ids are 16-bit."""


class ChannelLimitError(LogError):
    """A new channel in a file that has :data:`MAX_CHANNELS` already."""


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


def _nonfinite_path(value: Any, path: str = "$") -> str | None:
    """JSON path of the first NaN or infinity inside ``value``, or None."""
    if isinstance(value, float | np.floating):
        return None if math.isfinite(value) else path
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, Mapping):
        items: Iterable[tuple[Any, Any]] = value.items()
    elif isinstance(value, list | tuple):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = _nonfinite_path(item, f"{path}[{key!r}]")
        if found is not None:
            return found
    return None


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
_ORJSON_ANY_KEYS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS  # 60 % slower: on demand


def _encode(topic: str, message: Mapping[str, Any]) -> bytes:
    """Compact JSON; floats in their shortest round-trip form, so they read back bit for bit.

    orjson, not the standard ``json``: a 100-agent scene update is 400 KB of JSON, and the
    standard encoder took 12.5 ms for it, orjson 0.7 ms (the recorder encodes one per step).
    orjson writes NaN and infinity as ``null``: an output holding ``null`` is searched for them.
    """
    if not isinstance(message, Mapping):
        raise LogError(f"{topic}: a message must be a dict, not {type(message).__name__}")
    try:
        try:
            data = orjson.dumps(message, default=_json_default, option=_ORJSON_OPTIONS)
        except TypeError:  # orjson.JSONEncodeError is one; a key that is not a str, say
            data = orjson.dumps(message, default=_json_default, option=_ORJSON_ANY_KEYS)
    except TypeError as e:
        raise LogError(
            f"{topic}: {e}; log dicts with str keys of str, int, float, bool, None, lists "
            "and numpy arrays"
        ) from e
    if b"null" in data:
        where = _nonfinite_path(message)
        if where is not None:
            raise LogError(
                f"{topic}: {where} is not finite; JSON has no NaN or infinity. Replace it by a "
                "finite value or None before logging"
            )
    return data


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # a Message record: opcode, length, channel, sequence, times
_MESSAGE_OPCODE = 0x05


class _FastIndex(MessageIndex):
    """A chunk's message index of one channel, written in one pack (the same bytes)."""

    def write(self, stream: Any) -> None:
        recs = self.records
        flat = [v for rec in recs for v in rec]
        stream.write(struct.pack(f"<BQHI{len(flat)}Q", 0x07, 6 + 16 * len(recs), self.channel_id,
                                 16 * len(recs), *flat))


class _FastAppend:
    """``Writer.add_message`` in one struct pack: what it does (the file's statistics, the
    chunk's times and message index, the record, the chunk closed when full), without building a
    ``Message`` object and writing it field by field (about 40 us a message, a third of what the
    recorder spent per message). It reaches into the mcap writer's private state; ``ok`` is
    False when that is not what this mcap version has, and the writer then calls add_message
    (tests/broker/test_writer_fast.py checks that both write the same bytes)."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        try:
            self.stats = writer._Writer__statistics  # noqa: SLF001
            self.chunk = writer._Writer__chunk_builder  # noqa: SLF001
            self.chunk_size = writer._Writer__chunk_size  # noqa: SLF001
            self.finalize = writer._Writer__maybe_finalize_chunk  # noqa: SLF001
            self.ok = (self.chunk is not None and hasattr(self.chunk, "message_indices")
                       and hasattr(self.chunk.record_writer, "_buffer")
                       and hasattr(self.stats, "channel_message_counts"))
        except AttributeError:
            self.ok = False

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self.add_many(((channel_id, log_time, data, publish_time, sequence),))

    def add_many(self, records: Iterable[tuple[int, int, bytes, int, int]]) -> None:
        """:meth:`add` of each ``(channel_id, log_time, data, publish_time, sequence)``, in order
        (the recorder's runs of States: one call, not one a message)."""
        st, ch = self.stats, self.chunk
        counts = st.channel_message_counts
        indices = ch.message_indices
        pack = _MESSAGE_HEAD.pack
        size = self.chunk_size
        for channel_id, log_time, data, publish_time, sequence in records:
            if st.message_count == 0 or log_time < st.message_start_time:
                st.message_start_time = log_time
            if log_time > st.message_end_time:
                st.message_end_time = log_time
            counts[channel_id] += 1
            st.message_count += 1
            if ch.num_messages == 0 or log_time < ch.message_start_time:
                ch.message_start_time = log_time
            if log_time > ch.message_end_time:
                ch.message_end_time = log_time
            buf = ch.record_writer._buffer  # noqa: SLF001
            offset = buf.tell()
            index = indices.get(channel_id)
            if index is None:
                indices[channel_id] = _FastIndex(channel_id=channel_id, records=[(log_time, offset)])
            else:
                index.records.append((log_time, offset))
            ch.num_messages += 1
            buf.write(pack(_MESSAGE_OPCODE, 22 + len(data), channel_id, sequence, log_time, publish_time)
                      + data)
            if offset + 31 + len(data) > size:
                self.finalize()


def _check_schema(schema_name: str, json_schema: Mapping[str, Any]) -> None:
    if not schema_name:
        raise LogError("schema_name is empty; name the schema, e.g. 'deepteams.AgentState'")
    if not isinstance(json_schema, Mapping) or json_schema.get("type") != "object":
        found = json_schema.get("type") if isinstance(json_schema, Mapping) else json_schema
        raise LogError(
            f'schema {schema_name}: the root must have "type": "object" (Foxglove requires an '
            f"object per message), found {found!r}"
        )
    stack: list[Any] = [json_schema]
    while stack:
        node = stack.pop()
        if isinstance(node, Mapping):
            ref = node.get("$ref")
            if isinstance(ref, str) and not ref.startswith("#"):
                raise LogError(
                    f"schema {schema_name}: external $ref {ref!r} cannot be resolved by "
                    "Foxglove; inline the definition"
                )
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)


def _check_time(name: str, value: int) -> int:
    if not isinstance(value, int | np.integer) or isinstance(value, bool):
        raise LogError(f"{name} must be an integer count of nanoseconds, not {value!r}")
    if not 0 <= value < _UINT64:
        raise LogError(f"{name} = {value} is outside 0 .. 2**64-1 nanoseconds")
    return int(value)


# --------------------------------------------------------------------------------------------
# Writing


@dataclass(frozen=True)
class _ChannelInfo:
    id: int
    schema_name: str
    schema_data: bytes


class LogWriter:
    """Writes JSON messages to a new MCAP file; use it as a context manager.

    >>> with LogWriter("run.mcap") as log:                          # doctest: +SKIP
    ...     log.channel("/agents/state", "deepteams.AgentState", schema)
    ...     log.write("/agents/state", {"x": [0.5]}, log_time_ns=t, publish_time_ns=t, sequence=0)

    ``flush_interval_s=None`` disables flushing by time (chunks then close at ``chunk_size``).
    Methods are thread-safe. An existing file is only replaced with ``overwrite=True``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = CHUNK_SIZE,
        flush_interval_s: float | None = FLUSH_INTERVAL_S,
        overwrite: bool = False,
        profile: str = "",
    ) -> None:
        if chunk_size <= 0:
            raise LogError(f"chunk_size must be positive bytes, not {chunk_size}")
        if flush_interval_s is not None and flush_interval_s < 0:
            raise LogError(f"flush_interval_s must be >= 0 seconds or None, not {flush_interval_s}")
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError as e:
            raise LogError(f"{self.path} exists; choose a new path or pass overwrite=True") from e
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression())
            self._writer.start(profile=profile, library=_LIBRARY)
            self._fast = _FastAppend(self._writer)
        except BaseException:
            self._file.close()
            raise
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self._lock = threading.Lock()
        self._channels: dict[str, _ChannelInfo] = {}
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._finished = False
        self.messages_written = 0

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.finish()

    @property
    def finished(self) -> bool:
        return self._finished

    def channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """Registers ``topic`` once and returns its channel id.

        Registering the same topic again with the same schema returns the same id; with a
        different schema it raises LogError.
        """
        if not topic:
            raise LogError("topic is empty; give every channel a topic such as '/scene'")
        _check_schema(schema_name, json_schema)
        data = json.dumps(json_schema, allow_nan=False, separators=(",", ":")).encode()
        with self._lock:
            self._check_open()
            return self._register(topic, schema_name, data, {})

    def write(
        self,
        topic: str,
        message: Mapping[str, Any],
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Appends one message on a registered channel.

        ``publish_time_ns`` defaults to ``log_time_ns``; ``sequence`` is an MCAP uint32.
        """
        log_time = _check_time("log_time_ns", log_time_ns)
        publish_time = (
            log_time if publish_time_ns is None else _check_time("publish_time_ns", publish_time_ns)
        )
        if not isinstance(sequence, int | np.integer) or not 0 <= sequence < _UINT32:
            raise LogError(f"{topic}: sequence {sequence!r} must be an integer in 0 .. 2**32-1")
        self._append(topic, _encode(topic, message), log_time, publish_time, int(sequence))

    def write_json(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int,
                   sequence: int) -> None:
        """:meth:`write` of a message already encoded (compact JSON of finite numbers, times in
        0 .. 2**64-1 and the sequence in 0 .. 2**32-1, as the caller checked): the recorder's
        hot path, which encodes a message once for the file and the live view."""
        self._append(topic, data, log_time_ns, publish_time_ns, sequence)

    def write_json_pair(self, topic: str, data: bytes, topic2: str, data2: bytes, log_time_ns: int,
                        publish_time_ns: int, sequence: int) -> None:
        """Two :meth:`write_json` of the same times and sequence in one append (a message's JSON
        and its raw payload)."""
        with self._lock:
            if self._finished:
                self._check_open()
            info, info2 = self._channels.get(topic), self._channels.get(topic2)
            if info is None or info2 is None:
                missing = topic if info is None else topic2
                raise LogError(f"{missing}: no such channel; call channel({missing!r}, ...) first")
            add = self._fast.add if self._fast.ok else self._writer.add_message
            add(info.id, log_time_ns, data, publish_time_ns, sequence)
            add(info2.id, log_time_ns, data2, publish_time_ns, sequence)
            self.messages_written += 2
            if self._flush_interval is not None:
                now = time.monotonic()
                if now - self._last_flush >= self._flush_interval:
                    self._flush(now)

    def channel_id(self, topic: str) -> int:
        """The id of channel ``topic`` (LogError if there is none), for :meth:`write_many`."""
        info = self._channels.get(topic)
        if info is None:
            raise LogError(f"{topic}: no such channel; call channel({topic!r}, ...) first")
        return info.id

    def write_many(self, records: list[tuple[int, int, bytes, int, int]]) -> None:
        """:meth:`write_json` of each ``(channel_id, log_time_ns, data, publish_time_ns,
        sequence)`` in order, the caller having checked them as there (ids from
        :meth:`channel_id`)."""
        with self._lock:
            if self._finished:
                self._check_open()
            if self._fast.ok:
                self._fast.add_many(records)
            else:
                for channel_id, log_time, data, publish_time, sequence in records:
                    self._writer.add_message(channel_id, log_time, data, publish_time, sequence)
            self.messages_written += len(records)
            if self._flush_interval is not None:
                now = time.monotonic()
                if now - self._last_flush >= self._flush_interval:
                    self._flush(now)

    def _append(self, topic: str, data: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        with self._lock:
            if self._finished:
                self._check_open()
            info = self._channels.get(topic)
            if info is None:
                raise LogError(f"{topic}: no such channel; call channel({topic!r}, ...) first")
            if self._fast.ok:
                self._fast.add(info.id, log_time, data, publish_time, sequence)
            else:
                self._writer.add_message(info.id, log_time, data, publish_time, sequence)
            self.messages_written += 1
            if self._flush_interval is not None:
                now = time.monotonic()
                if now - self._last_flush >= self._flush_interval:
                    self._flush(now)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Adds a named record of string pairs (run configuration, versions) and flushes; the
        run's record (``deepteams.run``) gets this code's ``version`` and ``commit`` unless it
        has its own (a recovered file keeps its writer's)."""
        if name == _RUN_RECORD:
            data = {**provenance(), **data}
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise LogError(f"metadata {name!r}: keys and values must be str; fix {bad[:3]}")
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, dict(data))
            self._file.flush()

    def add_attachment(
        self,
        name: str,
        media_type: str,
        data: bytes,
        log_time_ns: int,
        *,
        create_time_ns: int = 0,
    ) -> None:
        """Adds a file (e.g. the scenario TOML, ``media_type="application/toml"``) and flushes."""
        log_time = _check_time("log_time_ns", log_time_ns)
        create_time = _check_time("create_time_ns", create_time_ns)
        with self._lock:
            self._check_open()
            self._writer.add_attachment(create_time, log_time, name, media_type, bytes(data))
            self._file.flush()

    def flush(self) -> None:
        """Closes the open chunk and hands everything written so far to the OS."""
        with self._lock:
            self._check_open()
            self._flush()

    def finish(self) -> None:
        """Writes the summary and footer, fsyncs and closes. Safe to call more than once."""
        with self._lock:
            if self._finished:
                return
            self._finished = True
            try:
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()

    def _check_open(self) -> None:
        if self._finished:
            raise LogError(f"{self.path}: the log is finished; open a new LogWriter")

    @property
    def channel_count(self) -> int:
        """Channels registered so far (at most :data:`MAX_CHANNELS`)."""
        return len(self._channels)

    def _flush(self, now: float | None = None) -> None:
        self._writer.flush()
        self._last_flush = time.monotonic() if now is None else now

    def _register(
        self, topic: str, schema_name: str, schema_data: bytes, metadata: dict[str, str]
    ) -> int:
        existing = self._channels.get(topic)
        if existing is not None:
            if (existing.schema_name, existing.schema_data) == (schema_name, schema_data):
                return existing.id
            raise LogError(
                f"{topic}: already registered with schema {existing.schema_name}; "
                "use one schema per topic (or a new topic)"
            )
        key = (schema_name, schema_data)
        schema_id = self._schemas.get(key)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                schema_name, SchemaEncoding.JSONSchema, schema_data
            )
            self._schemas[key] = schema_id
        if len(self._channels) >= MAX_CHANNELS:
            raise ChannelLimitError(
                f"{topic}: this file already has {len(self._channels)} channels, the most an MCAP "
                "file can hold (its channel ids are 16-bit)")
        channel_id = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id, metadata)
        self._channels[topic] = _ChannelInfo(channel_id, schema_name, schema_data)
        return channel_id


def raw_message(raw: bytes) -> dict[str, str]:
    """The JSON form of a raw payload (schema ``deepteams.RawPayload``; :func:`decode_raw`)."""
    if not isinstance(raw, bytes | bytearray | memoryview):
        raise LogError(f"raw must be the payload bytes, not {type(raw).__name__}")
    return {"encoding": "msgpack", "data": base64.b64encode(raw).decode("ascii")}


def raw_json(raw: bytes) -> bytes:
    """:func:`raw_message` already encoded: the bytes :meth:`LogWriter.write` would write for it.

    >>> raw_json(b"\\x93") == orjson.dumps(raw_message(b"\\x93"))
    True
    """
    return b'{"encoding":"msgpack","data":"' + base64.b64encode(raw) + b'"}'


def decode_raw(message: Mapping[str, Any]) -> bytes:
    """The original payload bytes of a message read from a ``/raw`` channel."""
    try:
        return base64.b64decode(message["data"], validate=True)
    except (KeyError, TypeError, binascii.Error) as e:
        raise LogError(f"not a {RAW_SCHEMA_NAME} message: {e!r}") from e
