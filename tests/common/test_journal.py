"""One journal per process (common/runtime/journal.py): the counts a restart continues are the
counters after every put, a kill never leaves an unreadable file, a torn tail hides nothing
appended after it, and an agent's step is one write."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deepteams.common.runtime.bus import Outbox, free_endpoint, make_config
from deepteams.common.runtime.journal import FACT, SENT, START, Journal, read_journal
from deepteams.common.runtime.views import note_aggregate, resume_of
from deepteams.common.wire import Event, Keys, Shapes, State, encode


def _session() -> zenoh.Session:
    return zenoh.open(make_config("peer", listen=[free_endpoint()]))


def _event(seq: int, text: str = "") -> Event:
    return Event(3, 0, seq, 1_700_000_000_000_000_000, kind="k", agent=3, text=text)


def test_the_journal_equals_the_counters_after_every_put_and_a_restart_continues_them(tmp_path) -> None:
    path = tmp_path / "agent-3.jnl"
    keys = [f"deepteams/r/agent/3/k{i}" for i in range(3)]
    with _session() as s:
        out = Outbox(s, 3, cache=0)
        out.persist(Journal(path, "r"))
        for n in range(30):
            key = keys[n % 3]
            out.put(key, _event(out.next_seq(key), "x" * n))
            saved = read_journal(path, "r").per_key()
            assert saved == dict(out.per_key)
            assert sum(c for c, _, _ in saved.values()) == out.messages == n + 1
            assert sum(b for _, b, _ in saved.values()) == out.bytes
        total, size = out.messages, out.bytes
        out.close()
        again = Outbox(s, 3, cache=0)
        again.persist(Journal(path, "r", fresh=False), resume=read_journal(path, "r"))
        assert (again.messages, again.bytes) == (total, size)
        assert again.next_seq(keys[0]) == 11  # 10 puts on it before
        assert again.killed_last == {k: [10] for k in keys}  # each key's last: maybe unsent
        again.put(keys[0], _event(11))
        again.close()
        view = read_journal(path, "r")
        assert view.starts() == 2 and view.killed_last() == {k: [10] for k in keys}
        other = Outbox(s, 3, cache=0)
        other.persist(Journal(path, "another run", fresh=False), resume=read_journal(path, "another run"))
        assert (other.messages, dict(other.per_key)) == (0, {})  # another run's file: not continued
        other.put(keys[0], _event(1))
        other.close()
        assert read_journal(path, "r").records == [] and read_journal(path, "another run").per_key() == {
            keys[0]: [1, len(encode(_event(1))), 1]}


def test_an_agent_step_is_one_write_with_the_aggregate_before_the_state(tmp_path, monkeypatch) -> None:
    """The checkpoint is no longer a write of its own: the aggregate fact goes out with the State."""
    path = tmp_path / "agent-0.jnl"
    keys, shapes = Keys("r"), Shapes(d_x=2, d_u=2, m=1)
    j = Journal(path, "r")
    out = Outbox(None, 0, cache=0)  # type: ignore[arg-type]
    out.persist(j)
    out.shared = None
    writes: list[int] = []
    real = os.write
    monkeypatch.setattr(os, "write", lambda fd, b: writes.append(len(b)) or real(fd, b))
    key = keys.state(0)
    for k in range(5):
        if k > 0:
            note_aggregate(j, 0, k - 1, np.full((1, 2), float(k)))
        j.sent(key, out.next_seq(key), encode(State(0, k, k + 1, 1, x=(float(k), 0.0), contrib=(0.0, 0.0),
                                                  u_prev=(0.1 * k, 0.0), slack=0.0)))
    assert len(writes) == 5  # one per step
    monkeypatch.undo()
    j.close()
    view = read_journal(path, "r")
    assert [r.kind for r in view.records[:4]] == [START, SENT, FACT, SENT]
    r = resume_of(view, keys, 0, shapes, 1)
    assert r is not None and r.step == 4 and r.x.tolist() == [4.0, 0.0] and r.u_prev.tolist() == [0.4, 0.0]
    assert sorted(r.Xs) == [0, 1, 2, 3] and r.Xs[2].tolist() == [[3.0, 3.0]]


def test_a_torn_tail_drops_one_record_and_hides_nothing_appended_after_it(tmp_path) -> None:
    path = tmp_path / "agent-0.jnl"
    j = Journal(path, "r")
    payloads = [bytes([i]) * (i % 7 + 1) for i in range(40)]
    for i, p in enumerate(payloads):
        j.sent(f"k/{i % 3}", i + 1, p)
    j.close()
    whole = path.read_bytes()
    for cut in range(1, 12):  # a kill in the middle of the last record: the others stand
        path.write_bytes(whole[:-cut])
        assert sum(1 for _ in read_journal(path, "r").sent()) == len(payloads) - 1
    j = Journal(path, "r", fresh=False)  # a restart appends after the torn record
    j.sent("k/0", 99, b"after")
    j.close()
    got = [r.body for r in read_journal(path, "r").sent()]
    assert len(got) == len(payloads) and got[-1] == b"after"
    path.write_bytes(b"\xff" * 64)  # not this format: nothing
    assert not read_journal(path)
    assert not read_journal(tmp_path / "absent.jnl")


def test_a_journal_that_cannot_be_written_stops_and_the_puts_go_on(tmp_path) -> None:
    (tmp_path / "file").write_text("not a folder")
    j = Journal(tmp_path / "file" / "agent-0.jnl", "r")  # its folder is a file: every write fails
    j.sent("k", 1, b"a")
    j.sent("k", 2, b"b")
    assert j.failed is not None and "agent-0.jnl" in j.failed
    j.close()


def _putter(path: Path, keys: list[str], ready_w: int) -> None:
    with _session() as s:
        os.write(ready_w, b"r")
        out = Outbox(s, 3, cache=0)
        out.persist(Journal(path, "r", fresh=False), resume=read_journal(path, "r"))
        for n in range(10**7):
            key = keys[n % len(keys)]
            out.put(key, _event(out.next_seq(key)))


@pytest.mark.processes
def test_a_killed_putter_leaves_a_readable_consistent_journal(tmp_path) -> None:
    """Real processes killed at arbitrary moments while they put: every journal they leave reads,
    each key's count, bytes and last sequence agree, and each restart continues the counts."""
    path = tmp_path / "agent-3.jnl"
    keys = [f"deepteams/r/agent/3/key{i:03d}" for i in range(40)]
    previous = 0
    for kill in range(12):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            try:
                os.close(r)
                _putter(path, keys, w)
            finally:
                os._exit(1)
        os.close(w)
        assert os.read(r, 1) == b"r"  # bounded: the child writes it or dies (EOF)
        os.close(r)
        time.sleep(0.002 + 0.009 * kill)  # kill at varied moments: in persist, mid-puts
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        view = read_journal(path, "r")
        per_key = view.per_key()
        for key, (count, nbytes, last) in per_key.items():
            seqs = [rec.seq for rec in view.sent(key)]
            assert seqs == list(range(1, count + 1)) and last == count, key
            assert nbytes == sum(len(encode(_event(q))) for q in seqs), key
        total = sum(c for c, _, _ in per_key.values())
        assert total >= previous  # a restart continued the counts
        previous = total
    assert previous > 0
