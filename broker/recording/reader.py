"""Reading MCAP logs of JSON messages back, also after the writer crashed.

Every message is decoded from JSON (message encoding ``json``; the logs :mod:`.writer` writes)
into a dict; NaN and infinity are refused, as the writer never writes them.

Crashed writers
    A file whose writer died has no summary and no footer. ``read_messages``,
    ``read_metadata`` and ``read_attachments`` then scan it record by record, keeping every
    complete record and every chunk whose CRC checks; :func:`.recover.recover` rewrites such a
    file into a finished, indexed one. :func:`scan_records` is that scan.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap.writer import MCAP0_MAGIC

from deepteams.common.errors import LogError

__all__ = [
    "LoggedMessage",
    "LoggedAttachment",
    "is_finished",
    "read_messages",
    "read_metadata",
    "read_attachments",
    "ScanStats",
    "scan_records",
    "reading",
    "open_reader",
]

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_FOOTER_RECORD_SIZE = _RECORD_HEAD.size + 8 + 8 + 4


def _zstd_error() -> tuple[type[BaseException], ...]:
    try:
        import zstandard
    except ImportError:
        return ()
    return (zstandard.ZstdError,)


# Anything that can go wrong while decoding one complete record means it is corrupt.
# (lz4 reports bad frames as RuntimeError; CRC and UTF-8 failures are ValueErrors.)
# What mcap's reader raises on a damaged file (lengths past the end, bad UTF-8, ids that were
# never declared, integers too large, a length that asks for more memory than there is): every
# one becomes a LogError naming the file.
_CORRUPT_RECORD = (McapError, struct.error, ValueError, RuntimeError, KeyError, IndexError, EOFError,
                   OverflowError, OSError, MemoryError, *_zstd_error())


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def _decode(topic: str, data: bytes) -> dict[str, Any]:
    try:
        value = json.loads(data, parse_constant=_reject_constant)
    except ValueError as e:
        raise LogError(f"{topic}: message is not valid JSON ({e})") from e
    if not isinstance(value, dict):
        raise LogError(f"{topic}: message is JSON {type(value).__name__}, expected an object")
    return value


# --------------------------------------------------------------------------------------------
# Reading


class LoggedMessage(NamedTuple):
    """One message as read back; ``schema_name`` is "" on a channel without schema."""

    topic: str
    schema_name: str
    message: dict[str, Any]
    log_time_ns: int
    publish_time_ns: int
    sequence: int


@dataclass(frozen=True)
class LoggedAttachment:
    name: str
    media_type: str
    data: bytes
    log_time_ns: int
    create_time_ns: int


def is_finished(path: str | os.PathLike[str]) -> bool:
    """True if the file ends with a footer and the closing magic (its writer finished)."""
    with open(path, "rb") as f:
        return _has_footer(f)


def _has_footer(f: BinaryIO) -> bool:
    size = f.seek(0, io.SEEK_END)
    if size < 2 * len(MCAP0_MAGIC) + _FOOTER_RECORD_SIZE:
        return False
    f.seek(size - len(MCAP0_MAGIC) - _FOOTER_RECORD_SIZE)
    tail = f.read()
    opcode, length = _RECORD_HEAD.unpack_from(tail)
    return (
        opcode == Opcode.FOOTER
        and length == _FOOTER_RECORD_SIZE - _RECORD_HEAD.size
        and tail.endswith(MCAP0_MAGIC)
    )


def _logged(topic: str, schema: Schema | None, channel: Channel, msg: Message) -> LoggedMessage:
    if channel.message_encoding != MessageEncoding.JSON:
        raise LogError(
            f"{topic}: message encoding {channel.message_encoding!r}; deepteams logs hold json"
        )
    return LoggedMessage(
        topic=topic,
        schema_name="" if schema is None else schema.name,
        message=_decode(topic, msg.data),
        log_time_ns=msg.log_time,
        publish_time_ns=msg.publish_time,
        sequence=msg.sequence,
    )


def open_reader(f: BinaryIO) -> SeekingReader:
    """mcap's reader of a finished file, refusing a record longer than the file itself (a
    damaged length field would otherwise have it allocate up to 4 GiB, or fail with MemoryError)."""
    size = os.fstat(f.fileno()).st_size
    return SeekingReader(f, record_size_limit=max(size, 1 << 16))


def read_messages(
    path: str | os.PathLike[str], *, topics: Iterable[str] | None = None
) -> Iterator[LoggedMessage]:
    """Every message (of ``topics``, if given) in log-time order, decoded.

    A finished file is read through its index, one chunk at a time. A file whose writer died
    is scanned and its complete chunks are sorted in memory; for large ones ``recover`` first.
    """
    wanted = None if topics is None else set(topics)
    with open(path, "rb") as f:
        if not _has_footer(f):
            yield from _read_unfinished(f, wanted)
            return
        f.seek(0)
        try:
            for schema, channel, msg in open_reader(f).iter_messages(topics=wanted):
                yield _logged(channel.topic, schema, channel, msg)
        except LogError:
            raise
        except _CORRUPT_RECORD as e:
            raise _damaged(path, e) from e


def _read_unfinished(f: BinaryIO, wanted: set[str] | None) -> Iterator[LoggedMessage]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: list[LoggedMessage] = []
    for record in scan_records(f, ScanStats()):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise LogError(f"message on unknown channel {record.channel_id}; the file is damaged: "
                               "try deepteams log recover FILE")
            if wanted is None or channel.topic in wanted:
                schema = schemas.get(channel.schema_id)
                out.append(_logged(channel.topic, schema, channel, record))
    out.sort(key=lambda m: m.log_time_ns)
    yield from out


def _damaged(path: str | os.PathLike[str], e: BaseException) -> LogError:
    """What a damaged file's reader says: the error and the command that rewrites what is left."""
    return LogError(f"{path}: damaged ({type(e).__name__}: {e}); try deepteams log recover {path}")


@contextlib.contextmanager
def reading(path: str | os.PathLike[str]) -> Iterator[None]:
    """Any error of a damaged file as a LogError naming it (never a traceback of mcap's)."""
    try:
        yield
    except LogError:
        raise
    except _CORRUPT_RECORD as e:
        raise _damaged(path, e) from e


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records by name; of records sharing a name the last one wins."""
    with open(path, "rb") as f, reading(path):
        if _has_footer(f):
            f.seek(0)
            records: Iterable[Any] = open_reader(f).iter_metadata()
        else:
            records = scan_records(f, ScanStats())
        return {r.name: dict(r.metadata) for r in records if isinstance(r, Metadata)}


def read_attachments(path: str | os.PathLike[str]) -> list[LoggedAttachment]:
    """Every attachment, in file order."""
    with open(path, "rb") as f, reading(path):
        if _has_footer(f):
            f.seek(0)
            records: Iterable[Any] = open_reader(f).iter_attachments()
        else:
            records = scan_records(f, ScanStats())
        return [
            LoggedAttachment(r.name, r.media_type, r.data, r.log_time, r.create_time)
            for r in records
            if isinstance(r, Attachment)
        ]


# --------------------------------------------------------------------------------------------
# Scanning a file record by record (works without summary or footer)


@dataclass
class ScanStats:
    data_end: bool = False  # reached DataEnd (or Footer): the data section is complete
    chunks: int = 0
    chunks_discarded: int = 0
    bytes_discarded: int = 0


_PARSERS = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.METADATA: Metadata.read,
    Opcode.ATTACHMENT: Attachment.read,
}


def _parse(opcode: int, body: bytes) -> list[McapRecord]:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    record = _PARSERS[opcode](stream)
    if isinstance(record, Chunk):
        return breakup_chunk(record, validate_crc=True)
    return [record]


def scan_records(f: BinaryIO, stats: ScanStats) -> Iterator[McapRecord]:
    """Header, Schema, Channel, Message, Metadata and Attachment records in file order.

    Stops at the end of the data section or at the first incomplete record; a complete chunk
    that fails to decompress or its CRC is skipped. ``stats`` counts what was left out.
    """
    size = f.seek(0, io.SEEK_END)
    f.seek(0)
    if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
        raise LogError("not an MCAP file (bad magic); nothing to read or recover")
    pos = len(MCAP0_MAGIC)
    while pos + _RECORD_HEAD.size <= size:
        opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
        end = pos + _RECORD_HEAD.size + length
        if end > size:
            break
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            stats.data_end = True
            return
        if opcode == Opcode.MESSAGE or opcode in _PARSERS:
            body = f.read(length)
            try:
                records = _parse(opcode, body)
            except _CORRUPT_RECORD:
                stats.bytes_discarded += end - pos
                stats.chunks_discarded += opcode == Opcode.CHUNK
            else:
                stats.chunks += opcode == Opcode.CHUNK
                yield from records
        else:
            f.seek(length, io.SEEK_CUR)
        pos = end
    stats.bytes_discarded += size - pos
