"""Tests of deepteams.broker.recording (writer, reader, recover): what is read back is exactly what
was written."""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from deepteams.agents.cli import main
from deepteams.broker.recording.reader import is_finished, read_attachments, read_messages, read_metadata
from deepteams.broker.recording.recover import recover
from deepteams.broker.recording.writer import RAW_SCHEMA, RAW_SCHEMA_NAME, LogWriter, decode_raw, raw_message
from deepteams.common.errors import LogError

STATE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"seq": {"type": "integer"}, "x": {"type": "number"}},
    "required": ["seq", "x"],
}
EDGE_FLOATS = [0.1, 1 / 3, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -1e-300]


def same(a: Any, b: Any) -> bool:
    """Equality that tells -0.0 from 0.0 and int from float (bit-exact for floats)."""
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and a.hex() == b.hex()
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def state(seq: int) -> dict[str, Any]:
    """The deterministic message number ``seq`` (also used by the killed child process)."""
    return {"seq": seq, "x": seq / 7, "v": [seq * 0.1, -seq / 3, math.pi * seq]}


def write_states(path: Path, n: int, **writer_options: Any) -> None:
    with LogWriter(path, **writer_options) as log:
        log.channel("/state", "deepteams.test.State", STATE_SCHEMA)
        log.add_metadata("run", {"scenario": "example1", "seed": "7"})
        for seq in range(n):
            log.write("/state", state(seq), log_time_ns=1_000 + seq, sequence=seq)


# --- round trips ---------------------------------------------------------------------------


def test_round_trip_is_exact_and_in_log_time_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    floats = EDGE_FLOATS + (rng.standard_normal(200) * 10.0 ** rng.integers(-30, 30, 200)).tolist()
    written = []
    path = tmp_path / "run.mcap"
    with LogWriter(path, chunk_size=512) as log:
        log.channel("/a", "deepteams.test.A", {"type": "object"})
        log.channel("/b", "deepteams.test.B", {"type": "object"})
        for k, x in enumerate(floats):
            topic = "/a" if k % 3 else "/b"
            message = {"x": x, "k": k, "big": 2**62 + k, "s": 'αβ\n"', "nested": {"l": [x, None]}}
            t = 10_000 - 7 * k if k % 2 else 10_000 + k  # out of order on purpose
            log.write(topic, message, log_time_ns=t, publish_time_ns=t + 5, sequence=k)
            written.append((t, k, topic, message))
    read = list(read_messages(path))
    assert [m.log_time_ns for m in read] == sorted(t for t, *_ in written)
    by_sequence = {m.sequence: m for m in read}
    for t, k, topic, message in written:
        got = by_sequence[k]
        assert (got.topic, got.log_time_ns, got.publish_time_ns) == (topic, t, t + 5)
        assert got.schema_name == f"deepteams.test.{topic[1].upper()}"
        assert same(got.message, message)


def test_numpy_values_are_logged_as_plain_json(tmp_path: Path) -> None:
    x = np.random.default_rng(0).standard_normal((4, 2))
    path = tmp_path / "np.mcap"
    with LogWriter(path) as log:
        log.channel("/np", "deepteams.test.Np", {"type": "object"})
        log.write("/np", {"x": x, "n": np.int64(3), "f": np.float64(0.1)}, log_time_ns=0)
    (got,) = read_messages(path)
    assert same(got.message, {"x": x.tolist(), "n": 3, "f": 0.1})


@settings(max_examples=40, deadline=None)
@given(
    st.dictionaries(
        st.text(max_size=5),
        st.recursive(
            st.none()
            | st.booleans()
            | st.integers(-(2**63), 2**63)
            | st.floats(allow_nan=False, allow_infinity=False)
            | st.text(max_size=8),
            lambda inner: (
                st.lists(inner, max_size=4)
                | st.dictionaries(st.text(max_size=4), inner, max_size=4)
            ),
            max_leaves=12,
        ),
        max_size=5,
    )
)
def test_any_json_object_round_trips(message: dict[str, Any]) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "h.mcap"
        with LogWriter(path) as log:
            log.channel("/h", "deepteams.test.H", {"type": "object"})
            log.write("/h", message, log_time_ns=1)
        (got,) = read_messages(path)
    assert same(got.message, message)


def test_topics_filter(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    with LogWriter(path) as log:
        for topic in ("/a", "/b", "/c"):
            log.channel(topic, "deepteams.test.T", {"type": "object"})
            log.write(topic, {"t": topic}, log_time_ns=1)
    assert [m.topic for m in read_messages(path, topics=["/a", "/c"])] == ["/a", "/c"]


def test_metadata_and_attachments_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    blob = bytes(range(256)) * 9
    with LogWriter(path) as log:
        log.add_metadata("run", {"scenario": "example1", "n": "1000"})
        log.add_metadata("versions", {"deepteams": "0.1.0"})
        log.add_attachment("scenario.toml", "application/toml", b"[cost]\nR = 1\n", 5)
        log.add_attachment("blob.bin", "application/octet-stream", blob, 6, create_time_ns=4)
    assert read_metadata(path) == {
        "run": {"scenario": "example1", "n": "1000"},
        "versions": {"deepteams": "0.1.0"},
    }
    toml, binary = read_attachments(path)
    assert (toml.name, toml.media_type, toml.data, toml.log_time_ns) == (
        "scenario.toml",
        "application/toml",
        b"[cost]\nR = 1\n",
        5,
    )
    assert (binary.data, binary.create_time_ns) == (blob, 4)


def test_raw_payload_is_kept_on_a_parallel_channel(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    payloads = [bytes([0x82, 0xA1, 0x78, k, 0xC4, 0x02, 0x00, 0xFF]) for k in range(5)]
    with LogWriter(path) as log:  # as the recorder writes them: raw/<key> beside the typed channel
        log.channel("/state", "deepteams.test.State", STATE_SCHEMA)
        log.channel("raw/state", RAW_SCHEMA_NAME, RAW_SCHEMA)
        for k, raw in enumerate(payloads):
            log.write("/state", state(k), log_time_ns=k, publish_time_ns=k + 1, sequence=k)
            log.write("raw/state", raw_message(raw), log_time_ns=k, publish_time_ns=k + 1, sequence=k)
    typed = list(read_messages(path, topics=["/state"]))
    raws = list(read_messages(path, topics=["raw/state"]))
    assert [m.schema_name for m in raws] == [RAW_SCHEMA_NAME] * 5
    assert [decode_raw(m.message) for m in raws] == payloads
    assert [(m.log_time_ns, m.publish_time_ns, m.sequence) for m in raws] == [
        (m.log_time_ns, m.publish_time_ns, m.sequence) for m in typed
    ]


# --- what is refused ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("message", "where"),
    [
        ({"x": float("nan")}, "['x']"),
        ({"a": [1.0, {"b": float("-inf")}]}, "['a'][1]['b']"),
        ({"x": np.array([0.0, np.inf])}, "['x'][1]"),
    ],
)
def test_non_finite_values_are_rejected(tmp_path: Path, message: dict, where: str) -> None:
    path = tmp_path / "nan.mcap"
    with LogWriter(path) as log:
        log.channel("/x", "deepteams.test.X", {"type": "object"})
        with pytest.raises(LogError, match="not finite") as info:
            log.write("/x", message, log_time_ns=1)
        assert where in str(info.value)
        log.write("/x", {"x": 1.0}, log_time_ns=2)  # the writer is still usable
    assert [m.message for m in read_messages(path)] == [{"x": 1.0}]


@pytest.mark.parametrize(
    ("schema", "match"),
    [
        ({"type": "array"}, '"type": "object"'),
        ({"properties": {}}, '"type": "object"'),
        ({"type": "object", "properties": {"p": {"$ref": "other.json#/P"}}}, "external"),
    ],
)
def test_bad_schemas_are_rejected(tmp_path: Path, schema: dict, match: str) -> None:
    with LogWriter(tmp_path / "s.mcap") as log, pytest.raises(LogError, match=match):
        log.channel("/x", "deepteams.test.X", schema)


def test_channels_are_registered_once_per_topic(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    with LogWriter(path) as log:
        first = log.channel("/x", "deepteams.test.X", {"type": "object"})
        assert log.channel("/x", "deepteams.test.X", {"type": "object"}) == first
        with pytest.raises(LogError, match="already registered"):
            log.channel("/x", "deepteams.test.Y", {"type": "object"})
        with pytest.raises(LogError, match="call channel"):
            log.write("/nope", {}, log_time_ns=0)
        with pytest.raises(LogError, match="2\\*\\*32"):
            log.write("/x", {}, log_time_ns=0, sequence=2**32)
        with pytest.raises(LogError, match="nanoseconds"):
            log.write("/x", {}, log_time_ns=-1)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.channels) == 1


def test_existing_file_is_not_overwritten_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "o.mcap"
    write_states(path, 3)
    with pytest.raises(LogError, match="overwrite=True"):
        LogWriter(path)
    write_states(path, 2, overwrite=True)
    assert len(list(read_messages(path))) == 2


# --- finishing ---------------------------------------------------------------------------


def test_finish_is_idempotent_and_final(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    log = LogWriter(path)
    log.channel("/x", "deepteams.test.X", {"type": "object"})
    log.write("/x", {"a": 1}, log_time_ns=1)
    assert not is_finished(path)
    log.finish()
    size = path.stat().st_size
    log.finish()
    with log:  # __exit__ finishes again, harmlessly
        pass
    assert log.finished and is_finished(path) and path.stat().st_size == size
    with pytest.raises(LogError, match="finished"):
        log.write("/x", {"a": 2}, log_time_ns=2)
    assert [m.message for m in read_messages(path)] == [{"a": 1}]


def test_an_exception_in_the_with_block_still_finishes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "e.mcap"
    with pytest.raises(KeyError), LogWriter(path) as log:
        log.channel("/x", "deepteams.test.X", {"type": "object"})
        log.write("/x", {"a": 1}, log_time_ns=1)
        raise KeyError("boom")
    assert is_finished(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 1


# --- crashes -----------------------------------------------------------------------------

CHILD = """
import sys, time
sys.path[:0] = [{tests!r}]
from test_mcaplog import STATE_SCHEMA, state
from deepteams.broker.recording.writer import LogWriter

log = LogWriter(sys.argv[1], chunk_size=4096)
log.channel("/state", "deepteams.test.State", STATE_SCHEMA)
log.add_metadata("run", {{"scenario": "killed"}})
log.add_attachment("note.txt", "text/plain", b"written before the crash", 1)
print("ready", flush=True)
deadline = time.monotonic() + 120.0  # killed long before; bounded all the same
seq = 0
while time.monotonic() < deadline:
    log.write("/state", state(seq), log_time_ns=time.time_ns(), sequence=seq)
    seq += 1
    time.sleep(0.0005)
"""

ON_DISK_BEFORE_KILL = 300  # messages seen in complete chunks before the writer is killed


def wait_for_messages(path: Path, count: int, timeout: float) -> int:
    """Poll the (unfinished) file until it holds at least ``count`` readable messages."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        seen = len(list(read_messages(path))) if path.exists() else 0
        if seen >= count:
            return seen
        time.sleep(0.02)
    raise AssertionError(f"{path}: fewer than {count} messages on disk within {timeout} s")


@pytest.fixture(scope="module")
def killed_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A log whose writer was SIGKILLed once its file held ON_DISK_BEFORE_KILL messages, and the
    number of messages that were readable in it just before the kill."""
    path = tmp_path_factory.mktemp("killed") / "killed.mcap"
    code = CHILD.format(tests=str(Path(__file__).parent))
    child = subprocess.Popen(
        [sys.executable, "-c", code, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert child.stdout is not None
        ready, _, _ = select.select([child.stdout], [], [], 60)
        assert ready and child.stdout.readline().strip() == "ready", "the writer did not start"
        seen = wait_for_messages(path, ON_DISK_BEFORE_KILL, 60)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=10)
    return path, seen


def test_killed_writer_leaves_every_complete_chunk_readable(killed_log: tuple[Path, int]) -> None:
    path, seen_before_kill = killed_log
    assert not is_finished(path)
    messages = list(read_messages(path))
    # Nothing that was on disk before the kill is lost; what is readable is a gap-free prefix.
    # (How much a crash loses in time: benchmarks/bench_crash_loss.py.)
    assert len(messages) >= seen_before_kill >= ON_DISK_BEFORE_KILL
    assert [m.sequence for m in messages] == list(range(len(messages)))
    assert all(same(m.message, state(m.sequence)) for m in messages)
    assert read_metadata(path) == {"run": {"scenario": "killed"}}
    assert [a.data for a in read_attachments(path)] == [b"written before the crash"]


@pytest.mark.parametrize("interval", [None, 0.05])
def test_a_write_after_the_flush_interval_puts_everything_on_disk(tmp_path: Path,
                                                                  interval: float | None) -> None:
    """With chunks too big to ever fill, the time-based flush alone bounds what a crash loses:
    the first write once the interval has passed closes the chunk (checked on every write).
    Without a flush interval the same writes stay in memory."""
    path = tmp_path / "live.mcap"
    log = LogWriter(path, chunk_size=64 * 1024 * 1024, flush_interval_s=interval)
    log.channel("/state", "deepteams.test.State", STATE_SCHEMA)
    for seq in range(10):
        log.write("/state", state(seq), log_time_ns=1_000 + seq, sequence=seq)
    # Any flush so far happened before this instant; once the clock has passed it by the
    # interval (checked, not guessed), the next write must flush all 11 messages.
    written_at = time.monotonic()
    while time.monotonic() < written_at + 0.05:  # the monotonic clock passes it: bounded
        time.sleep(0.01)
    log.write("/state", state(10), log_time_ns=1_010, sequence=10)
    # The writer is still open: no footer yet (and without any flush, not even the header).
    on_disk = [m.sequence for m in read_messages(path)] if path.stat().st_size else []
    assert on_disk == (list(range(11)) if interval is not None else [])
    log.finish()
    assert [m.sequence for m in read_messages(path)] == list(range(11))


def test_recover_rewrites_a_killed_log_as_an_indexed_file(killed_log: tuple[Path, int]) -> None:
    path, _ = killed_log
    before = list(read_messages(path))
    report = recover(path)
    assert report.dst == path.with_name("killed.recovered.mcap")
    assert not report.data_complete
    assert (report.messages, report.channels, report.schemas) == (len(before), 1, 1)
    assert (report.metadata, report.attachments) == (1, 1)
    assert report.chunks > 1 and report.chunks_discarded == 0 and report.messages_orphaned == 0
    assert report.bytes_discarded < path.stat().st_size
    assert is_finished(report.dst)
    with open(report.dst, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(before)
        assert summary.chunk_indexes and len(summary.metadata_indexes) == 1
        assert len(summary.attachment_indexes) == 1
        sequences = [message.sequence for _, _, message in reader.iter_messages()]
    assert sequences == list(range(len(before)))
    after = list(read_messages(report.dst))
    assert len(after) == len(before) and all(map(same, after, before))
    assert read_metadata(report.dst) == read_metadata(path)
    assert read_attachments(report.dst) == read_attachments(path)


@pytest.mark.parametrize("fraction", [0.02, 0.2, 0.37, 0.5, 0.81, 0.99, 1.0])
def test_any_truncation_keeps_a_prefix_and_recovers(tmp_path: Path, fraction: float) -> None:
    full = tmp_path / "full.mcap"
    write_states(full, 2000, chunk_size=2048)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    prefix = [m.sequence for m in read_messages(cut)]
    assert prefix == list(range(len(prefix)))
    report = recover(cut, tmp_path / "out.mcap")
    assert report.messages == len(prefix) and is_finished(report.dst)
    assert report.data_complete or fraction < 1.0
    assert [m.sequence for m in read_messages(report.dst)] == prefix


def test_recover_skips_a_corrupt_chunk_and_keeps_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    write_states(path, 2000, chunk_size=2048)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    second = chunks[1]
    data = bytearray(path.read_bytes())
    data[second.chunk_start_offset + second.chunk_length - 5] ^= 0xFF  # inside its data
    path.write_bytes(data)
    report = recover(path)
    assert report.chunks_discarded == 1 and report.chunks == len(chunks) - 1
    with open(path.with_name("c.recovered.mcap"), "rb") as f:
        kept = [m.sequence for _, _, m in make_reader(f).iter_messages()]
    assert report.messages == len(kept) and 0 in kept and 1999 in kept
    assert len(kept) < 2000


def test_recover_refuses_to_overwrite_its_source(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_states(path, 3)
    with pytest.raises(LogError, match="source"):
        recover(path, path)
    not_mcap = tmp_path / "n.mcap"
    not_mcap.write_bytes(b"hello world, not an mcap file")
    with pytest.raises(LogError, match="magic"):
        recover(not_mcap)


def test_command_line_recover(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "cli.mcap"
    write_states(path, 50, chunk_size=512)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert main(["log", "recover", str(path), "--out", str(tmp_path / "fixed.mcap")]) == 0
    assert "(truncated)" in capsys.readouterr().out
    kept = [m.sequence for m in read_messages(tmp_path / "fixed.mcap")]
    assert 0 < len(kept) < 50 and kept == list(range(len(kept)))
    assert main(["log", "recover", str(tmp_path / "missing.mcap")]) == 2


def test_recover_and_record_do_not_replace_a_file_unless_asked(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """`log recover t.mcap --out good.mcap` replaced the complete recording good.mcap with the
    truncated one's recovery (exit 0), as it did any file; a second recover replaced the first
    one's output. Now the file is kept and the command refused (exit 2) without --overwrite."""
    good, cut = tmp_path / "good.mcap", tmp_path / "t.mcap"
    write_states(good, 50, chunk_size=512)
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert main(["log", "recover", str(cut), "--out", str(good)]) == 2
    assert "--overwrite" in capsys.readouterr().err and good.read_bytes() == data
    assert main(["log", "recover", str(cut)]) == 0  # t.recovered.mcap
    first = (tmp_path / "t.recovered.mcap").read_bytes()
    assert main(["log", "recover", str(cut)]) == 2 and (tmp_path / "t.recovered.mcap").read_bytes() == first
    assert main(["log", "recover", str(cut), "--out", str(good), "--overwrite"]) == 0
    assert good.read_bytes() != data
    (tmp_path / "file").write_text("x")
    for out in (tmp_path, tmp_path / "file" / "r.mcap"):  # a folder; a path under a file
        assert main(["log", "recover", str(cut), "--out", str(out)]) == 2
        assert main(["record", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "is a directory" in err and "is a file" in err
    assert main(["record", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--out", str(good)]) == 2
    assert "--overwrite" in capsys.readouterr().err  # not the writer's "overwrite=True"
