"""A restarted process serves what its killed predecessor published to the recorder's history
query (common/sentlog.py): the samples that died with the predecessor's in-memory cache.

Real Zenoh sessions (a router and clients) in a child interpreter, so this process never opens
one; the recorder's own queries (its history selector, and the one it sends when a restarted
agent's token is back).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deepteams.common.sentlog import SentLog, read_sent

pytestmark = pytest.mark.processes

SCRIPT = r"""
import json, sys, zenoh
from pathlib import Path
from deepteams.broker.recording.loop import history_selector
from deepteams.common.bus import Outbox, free_endpoint, make_config
from deepteams.common.wire import State, decode

out_dir, keep_log = Path(sys.argv[1]), sys.argv[2] == "1"
ep = free_endpoint()
root = "deepteams/s1"
key = f"{root}/agent/3/state"
counts = out_dir / "3.out.json"

def replies(s, selector):
    return sorted(decode(r.ok.payload.to_bytes()).seq
                  for r in s.get(selector, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0)
                  if r.ok is not None and str(r.ok.key_expr) == key)

with zenoh.open(make_config("router", listen=[ep])) as router, \
        zenoh.open(make_config("client", connect=[ep])) as rec:
    with zenoh.open(make_config("client", connect=[ep])) as old:  # the process to be killed
        out = Outbox(old, 3, cache=4)
        out.persist(counts, restore=False, run="s1")
        for k in range(6):
            out.put(key, State(3, k, out.next_seq(key), 1000 + k, x=(1.0, float(k))))
        for _ in old.liveliness().get(f"{root}/**", timeout=2.0):  # after its declarations:
            pass                                                   # the router has them
        before = replies(rec, history_selector(root))
        out.close()
    if not keep_log:
        (out_dir / "3.sent").unlink()
    with zenoh.open(make_config("client", connect=[ep])) as new:  # its restart
        out = Outbox(new, 3, cache=4)
        out.persist(counts, restore=True, run="s1")
        for _ in new.liveliness().get(f"{root}/**", timeout=2.0):  # the router has its queryables
            pass
        after = replies(rec, history_selector(root))
        targeted = replies(rec, f"{root}/agent/3/**/@adv/**?_max=64;_anyke")
        out.close()
print(json.dumps({"before": before, "after": after, "targeted": targeted}))
"""


def _run(tmp_path: Path, keep_log: bool) -> dict:
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), "1" if keep_log else "0"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_without_the_log_a_restart_has_nothing_of_its_predecessors_samples(tmp_path: Path) -> None:
    got = _run(tmp_path, keep_log=False)
    assert got["before"] == [3, 4, 5, 6]  # the live process's cache held its last 4
    assert got["after"] == [] and got["targeted"] == []  # gone with it: the harm


def test_a_restart_serves_its_predecessors_last_samples_to_both_history_queries(tmp_path: Path) -> None:
    got = _run(tmp_path, keep_log=True)
    assert got["before"] == [3, 4, 5, 6]
    assert got["after"] == [3, 4, 5, 6] and got["targeted"] == [3, 4, 5, 6]


def test_the_log_keeps_every_record_whole_and_drops_a_cut_one(tmp_path: Path) -> None:
    path = tmp_path / "0.sent"
    log = SentLog(path)
    payloads = [bytes([i]) * (i % 7 + 1) for i in range(40)]
    for i, p in enumerate(payloads):
        log.append(f"k/{i % 3}", p)
    log.close()
    whole = path.read_bytes()
    got = read_sent(path, keep=100)
    assert {k: list(v) for k, v in got.items()} == {
        f"k/{j}": [p for i, p in enumerate(payloads) if i % 3 == j] for j in range(3)}
    for cut in range(1, 12):  # a kill in the middle of the last record: the others stand
        path.write_bytes(whole[:-cut])
        got = read_sent(path, keep=100)
        assert sum(len(v) for v in got.values()) == len(payloads) - 1
    path.write_bytes(b"\xff" * 64)  # not this format: nothing
    assert read_sent(path, keep=4) == {}
    assert read_sent(tmp_path / "absent.sent", keep=4) == {}


def test_a_restart_without_a_session_still_reads_its_counts_and_serves_nothing(tmp_path: Path) -> None:
    """A restart after the last step whose server is gone writes its result without a session
    (agents/agent.py: _finish_resumed): the sent log must not need one."""
    from deepteams.common.bus import Outbox

    SentLog(tmp_path / "3.sent").append("deepteams/s1/agent/3/state", b"x")
    out = Outbox(None, 3, cache=4)  # type: ignore[arg-type]
    out.persist(tmp_path / "3.out.json", restore=True, run="s1")
    assert out.restored is None
    out.close()


def test_a_log_that_cannot_be_written_stops_and_the_puts_go_on(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a folder")
    log = SentLog(tmp_path / "file" / "0.sent")  # its folder is a file: every write fails
    log.append("k", b"a")
    log.append("k", b"b")
    assert log.failed is not None and "0.sent" in log.failed
    log.close()
