"""The writer's one-pack message append writes the bytes mcap's own add_message writes."""

from __future__ import annotations

from pathlib import Path

from deepteams.broker.recording.reader import read_messages
from deepteams.broker.recording.writer import LogWriter, raw_json, raw_message

SCHEMA = {"type": "object"}


def _write(path: Path, fast: bool) -> bytes:
    with LogWriter(path, chunk_size=700, flush_interval_s=None) as log:
        if not fast:
            log._fast.ok = False  # noqa: SLF001 - mcap's add_message, the reference
        for topic in ("/a", "/b", "raw/c"):
            log.channel(topic, "t", SCHEMA)
        for k in range(60):  # out of order log times, several chunks, every channel
            t = 1_000 + (k * 37) % 50
            log.write_json("/a", b'{"k":%d}' % k, t, t + 1, k)
            log.write_json_pair("/b", b'{"b":%d}' % k, "raw/c", raw_json(bytes([k])), t, t, k % 7)
            if k % 9 == 0:
                log.write("/a", {"dict": k}, log_time_ns=t, sequence=k)
                log.flush()
            if k % 20 == 0:  # one call across several chunks (700 bytes), times out of order
                a, c = log.channel_id("/a"), log.channel_id("raw/c")
                log.write_many([(a if j % 3 else c, t + (j * 11) % 17, b'{"many":%d}' % j, t, j)
                                for j in range(40)])
    return path.read_bytes()


def test_the_fast_append_writes_what_mcap_writes(tmp_path: Path) -> None:
    fast, ref = _write(tmp_path / "fast.mcap", True), _write(tmp_path / "ref.mcap", False)
    assert fast == ref
    got = [(m.topic, m.message, m.log_time_ns) for m in read_messages(tmp_path / "fast.mcap")]
    assert len(got) == 60 * 3 + 7 + 3 * 40
    assert ("raw/c", raw_message(bytes([5])), 1_000 + (5 * 37) % 50) in got
