"""A restarted process serves what its killed predecessor published to the recorder's history
query (common/runtime/restored.py, from its journal): the samples that died with the
predecessor's in-memory cache.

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

from deepteams.common.runtime.bus import Outbox
from deepteams.common.runtime.journal import Journal, read_journal

pytestmark = pytest.mark.processes

SCRIPT = r"""
import json, sys, zenoh
from pathlib import Path
from deepteams.broker.recording.loop import history_selector
from deepteams.common.runtime.bus import Outbox, free_endpoint, make_config
from deepteams.common.runtime.journal import Journal, read_journal
from deepteams.common.wire import State, decode

out_dir, keep_log = Path(sys.argv[1]), sys.argv[2] == "1"
ep = free_endpoint()
root = "deepteams/s1"
key = f"{root}/agent/3/state"
journal = out_dir / "agent-3.jnl"

def replies(s, selector):
    return sorted(decode(r.ok.payload.to_bytes()).seq
                  for r in s.get(selector, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0)
                  if r.ok is not None and str(r.ok.key_expr) == key)

with zenoh.open(make_config("router", listen=[ep])) as router, \
        zenoh.open(make_config("client", connect=[ep])) as rec:
    with zenoh.open(make_config("client", connect=[ep])) as old:  # the process to be killed
        out = Outbox(old, 3, cache=4)
        out.persist(Journal(journal, "s1"))
        for k in range(6):
            out.put(key, State(3, k, out.next_seq(key), 1000 + k, x=(1.0, float(k))))
        for _ in old.liveliness().get(f"{root}/**", timeout=2.0):  # after its declarations:
            pass                                                   # the router has them
        before = replies(rec, history_selector(root))
        out.close()
    if not keep_log:
        journal.unlink()
    with zenoh.open(make_config("client", connect=[ep])) as new:  # its restart
        out = Outbox(new, 3, cache=4)
        out.persist(Journal(journal, "s1", fresh=False), resume=read_journal(journal, "s1"))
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


def test_a_restart_without_a_session_still_reads_its_counts_and_serves_nothing(tmp_path: Path) -> None:
    """A restart after the last step whose server is gone writes its result without a session
    (agents/agent.py: _finish_resumed): the journal must not need one."""
    path = tmp_path / "agent-3.jnl"
    j = Journal(path, "s1")
    j.sent("deepteams/s1/agent/3/state", 1, b"x")
    j.close()
    out = Outbox(None, 3, cache=4)  # type: ignore[arg-type]
    out.persist(Journal(path, "s1", fresh=False), resume=read_journal(path, "s1"))
    assert out.restored is None and out.messages == 1 and out.next_seq("deepteams/s1/agent/3/state") == 2
    out.close()
