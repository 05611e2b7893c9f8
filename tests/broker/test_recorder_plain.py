"""Every sample of a plain publisher (no cache, no sequence number) that passes a router is recorded.

Zenoh's advanced subscriber (zenoh-ext 1.10), which the recorder used to subscribe with, drops
a sample without a sequence number unless its timestamp is later than the last one it delivered
from the same timestamp source; a router stamps every sample it forwards, so samples of several
publishers arriving out of the router's timestamp order were lost: 13 to 21 messages of this
run each time (``DEEPTEAMS_PUBLISHER_CACHE=0``, the publishers plain). A real run: real
processes, router, recorder and MCAP file.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from broker_procs import run_cli

from deepteams.broker.analysis import analyze
from deepteams.common.runtime.bus import CACHE_ENV
from deepteams.common.runtime.views import recording_report

pytestmark = pytest.mark.processes



def test_a_run_of_plain_publishers_is_recorded_complete(tmp_path: Path) -> None:
    code, out, err = run_cli("run", "example1-constrained", "--n", "40", "--steps", "30",
                             "--out", str(tmp_path), "--json", "--no-progress", timeout=180,
                             env={CACHE_ENV: "0"})
    assert code == 0, err[-3000:]
    summary = json.loads(out)
    assert summary["status"] == "finished"
    rec = summary["recording"]
    assert rec["missing"] == 0 and rec["complete"], rec
    report = recording_report(tmp_path)
    assert summary["recorder"] == report  # what recording.json held is in summary.json
    assert report["drain"] == "complete" and report["totals"]["duplicates"] == 0, report["drain"]
    res = analyze(tmp_path)
    assert res["missing"] == 0 and res["states_missing"] == 0 and res["complete"]
    assert res["messages"] == rec["written"] == summary["messages"]
