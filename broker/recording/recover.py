"""Recovery: a crashed writer's MCAP file rewritten as a finished, indexed one."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.records import Attachment, Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.writer import Writer

from deepteams.broker.recording.reader import ScanStats, scan_records
from deepteams.broker.recording.writer import compression
from deepteams.common.errors import LogError

__all__ = ["RecoverReport", "recover"]

_RECOVER_CHUNK_SIZE = 1024 * 1024


@dataclass(frozen=True)
class RecoverReport:
    """What ``recover`` kept and what it had to leave out."""

    src: Path
    dst: Path
    data_complete: bool  # the source's data section ended with its DataEnd record
    messages: int
    chunks: int
    chunks_discarded: int
    schemas: int
    channels: int
    metadata: int
    attachments: int
    bytes_discarded: int
    messages_orphaned: int

    def __str__(self) -> str:
        state = "complete" if self.data_complete else "truncated"
        return (
            f"{self.src} ({state}) -> {self.dst}: {self.messages} messages from {self.chunks} "
            f"chunks, {self.channels} channels, {self.metadata} metadata, {self.attachments} "
            f"attachments; discarded {self.bytes_discarded} bytes "
            f"({self.chunks_discarded} corrupt chunks, {self.messages_orphaned} orphan messages)"
        )


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str] | None = None
) -> RecoverReport:
    """Rewrites ``src`` (typically left by a killed writer) as a finished, indexed MCAP file.

    Keeps header, schemas, channels, metadata, attachments and every message of every complete
    chunk, bytes unchanged. ``dst`` defaults to ``<stem>.recovered.mcap`` next to ``src``; it is
    written under a temporary name and renamed at the end.
    """
    src = Path(src)
    dst = src.with_name(f"{src.stem}.recovered.mcap") if dst is None else Path(dst)
    if dst.resolve() == src.resolve():
        raise LogError(f"recover: dst {dst} is the source; pick another destination")
    tmp = dst.with_name(dst.name + ".partial")
    stats = ScanStats()
    try:
        with open(src, "rb") as fin, open(tmp, "wb") as fout:
            counts = _copy_records(scan_records(fin, stats), fout)
            fout.flush()
            os.fsync(fout.fileno())
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return RecoverReport(
        src=src,
        dst=dst,
        data_complete=stats.data_end,
        chunks=stats.chunks,
        chunks_discarded=stats.chunks_discarded,
        bytes_discarded=stats.bytes_discarded,
        **counts,
    )


def _copy_records(records: Iterator[McapRecord], out: BinaryIO) -> dict[str, int]:
    first = next(records, None)
    if not isinstance(first, Header):
        raise LogError("recover: the file does not start with an MCAP header; cannot recover")
    writer = Writer(out, chunk_size=_RECOVER_CHUNK_SIZE, compression=compression())
    writer.start(profile=first.profile, library=first.library)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    counts = dict.fromkeys(
        ("messages", "schemas", "channels", "metadata", "attachments", "messages_orphaned"), 0
    )
    for r in records:
        if isinstance(r, Schema) and r.id not in schema_ids:
            schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
            counts["schemas"] += 1
        elif isinstance(r, Channel) and r.id not in channel_ids:
            if r.schema_id != 0 and r.schema_id not in schema_ids:
                continue  # its schema was in a corrupt chunk: messages become orphans
            schema_id = schema_ids.get(r.schema_id, 0)
            channel_ids[r.id] = writer.register_channel(
                r.topic, r.message_encoding, schema_id, dict(r.metadata)
            )
            counts["channels"] += 1
        elif isinstance(r, Message):
            channel_id = channel_ids.get(r.channel_id)
            if channel_id is None:
                counts["messages_orphaned"] += 1
                continue
            writer.add_message(channel_id, r.log_time, r.data, r.publish_time, r.sequence)
            counts["messages"] += 1
        elif isinstance(r, Metadata):
            writer.add_metadata(r.name, dict(r.metadata))
            counts["metadata"] += 1
        elif isinstance(r, Attachment):
            writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
            counts["attachments"] += 1
    writer.finish()
    return counts
