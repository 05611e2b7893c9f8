"""The Outbox's counts file: valid JSON equal to the counters after every put, continued by a
restarted process, and never torn by a SIGKILL (each put rewrites one key's fixed-width place,
within one page)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import zenoh

from deepteams.common.bus import Outbox, free_endpoint, make_config
from deepteams.common.counts import PAGE, SLOT, SLOT_LEN
from deepteams.common.wire import Event, encode


def _session() -> zenoh.Session:
    return zenoh.open(make_config("peer", listen=[free_endpoint()]))


def _event(seq: int, text: str = "") -> Event:
    return Event(3, 0, seq, 1_700_000_000_000_000_000, kind="k", agent=3, text=text)


def _read(path: Path) -> dict:
    return json.loads(path.read_bytes())


def test_the_file_equals_the_counters_after_every_put_and_a_restart_continues_them(tmp_path) -> None:
    path = tmp_path / "3.out.json"
    keys = [f"deepteams/r/agent/3/k{i}" for i in range(3)]
    with _session() as s:
        out = Outbox(s, 3, cache=0)
        out.persist(path, restore=False, run="r")
        assert _read(path) == {"run": "r", "killed_last": {}, "per_key": {}}
        for n in range(30):
            key = keys[n % 3]
            out.put(key, _event(out.next_seq(key), "x" * n))
            saved = _read(path)
            assert saved["per_key"] == {k: v for k, v in out.per_key.items()}
            assert sum(c for c, _, _ in saved["per_key"].values()) == out.messages == n + 1
            assert sum(b for _, b, _ in saved["per_key"].values()) == out.bytes
        total, size = out.messages, out.bytes
        out.close()
        again = Outbox(s, 3, cache=0)
        again.persist(path, restore=True, run="r")
        assert (again.messages, again.bytes) == (total, size)
        assert again.next_seq(keys[0]) == 11  # 10 puts on it before
        assert again.killed_last == {k: [10] for k in keys}  # each key's last: maybe unsent
        other = Outbox(s, 3, cache=0)
        other.persist(path, restore=True, run="another run")  # another run's file: not continued
        assert (other.messages, other.per_key) == (0, {})
        assert _read(path) == {"run": "another run", "killed_last": {}, "per_key": {}}  # padded over
        for o in (again, other):
            o.close()


def test_no_keys_place_crosses_a_page(tmp_path) -> None:
    path = tmp_path / "0.out.json"
    with _session() as s:
        out = Outbox(s, 0, cache=0)
        out.persist(path, restore=False, run="r")
        keys = [f"deepteams/r/agent/0/{'k' * (7 * i % 61)}{i}" for i in range(150)]
        for key in keys + keys:  # the second time through, each put patches its key's place
            out.put(key, _event(out.next_seq(key)))
        raw = path.read_bytes()
        assert len(raw) > 3 * PAGE  # the test crosses pages
        size = len(encode(_event(1)))
        for key, at in out._counts.slots.items():
            assert at // PAGE == (at + SLOT_LEN - 1) // PAGE
            assert raw[at:at + SLOT_LEN] == SLOT % (2, 2 * size, 2)
            assert raw[:at].endswith(json.dumps(key).encode() + b": [")
        assert _read(path)["per_key"] == {k: [2, 2 * size, 2] for k in keys}
        out.close()


def _putter(path: Path, keys: list[str], ready_w: int) -> None:
    with _session() as s:
        os.write(ready_w, b"r")
        out = Outbox(s, 3, cache=0)
        out.persist(path, restore=True, run="r")  # a kill may land here: a whole rewrite
        for n in range(10**7):
            # every 50th put on a key not used yet (a whole rewrite), the others on the first 40
            fresh = len(out.per_key)
            key = keys[fresh] if n % 50 == 0 and fresh < len(keys) else keys[n % min(40, fresh or 1)]
            out.put(key, _event(out.next_seq(key)))


def test_a_killed_putter_leaves_valid_consistent_counts(tmp_path) -> None:
    """Real processes killed at arbitrary moments while they put: every file they leave parses,
    and each key's count, bytes and last sequence agree."""
    path = tmp_path / "3.out.json"
    keys = [f"deepteams/r/agent/3/key{i:03d}" for i in range(400)]  # files of several pages
    sizes = [0]  # sizes[c]: the bytes of a key's first c messages
    previous = 0
    for kill in range(16):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                os.close(r)
                _putter(path, keys, w)
            finally:
                os._exit(code)
        os.close(w)
        assert os.read(r, 1) == b"r"  # bounded: the child writes it or dies (EOF)
        os.close(r)
        time.sleep(0.002 + 0.009 * kill)  # kill at varied moments: in persist, mid-puts
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        if not path.exists():  # killed before its first file
            continue
        per_key = _read(path)["per_key"]
        assert set(per_key) <= set(keys)
        for count, nbytes, last in per_key.values():
            while len(sizes) <= count:
                sizes.append(sizes[-1] + len(encode(_event(len(sizes)))))
            assert nbytes == sizes[count] and last == count
        total = sum(c for c, _, _ in per_key.values())
        assert total >= previous  # a restart continued the counts
        previous = total
    assert previous > 0 and path.stat().st_size > 2 * PAGE


def test_a_damaged_or_foreign_file_is_read_as_none(tmp_path) -> None:
    """Restore and lost_with_killed take nothing from a file not of this form (and do not die)."""
    from deepteams.common.counts import lost_with_killed, read_counts

    path = tmp_path / "agents" / "1.out.json"
    path.parent.mkdir()
    for text in ("[]", '{"run": "r", "per_key": {"k": [1, 2]}}', '{"run": "r", "killed_last": 3}',
                 '{"run": "r", "per_key": {"k": ["a", 2, 3]}}', "{", ""):
        path.write_text(text)
        assert read_counts(path, "r") == {}
        assert lost_with_killed(tmp_path, {}) == 0
    path.write_text('{"run": "r", "killed_last": {"k": [4]}, "per_key": {"k": [5, 50, 5]}}')
    assert read_counts(path, "r")["per_key"] == {"k": [5, 50, 5]}
    assert read_counts(path, "other run") == {}
    assert lost_with_killed(tmp_path, {"k": {1, 2}}) == 1 and lost_with_killed(tmp_path, {"k": {4}}) == 0
    with _session() as s:
        out = Outbox(s, 1, cache=0)
        out.persist(path, restore=True, run="r")
        assert (out.messages, out.bytes, out.next_seq("k")) == (5, 50, 6)
        out.persist(path, restore=False, run="r")  # persisted twice: the first file is closed
        out.close()
        out.put("k", _event(7))  # after close: counted, not written
        assert out.per_key["k"][0] == 6 and _read(path)["per_key"] == {"k": [5, 50, 5]}
