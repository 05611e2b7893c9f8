"""The recording complete across hosts (issue 28, item 3): a recorder that joined late takes what
it missed from the agents' journals over Zenoh, not from files on its own disk.

Real processes on loopback, each with its own directory as on separate machines: a
``deepteams broker``, one host's ``deepteams agent --ids`` (whose agents serve their journals and
stay while a recorder is there), and a ``deepteams record`` started once the agents are 30 steps
in, with the publishers' caches cut to 2 samples so that they cannot cover the gap. Without the
journals over Zenoh (``DEEPTEAMS_RECORDER_JOURNALS=0``) the recording misses those steps; with
them it is complete and its history check is clean.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tests_agents_procs import Launched, wait_for

from deepteams.broker.analysis import analyze
from deepteams.common.runtime.bus import free_endpoint

pytestmark = pytest.mark.processes

N, T = 6, 80
SC = ["example1-constrained", "--n", str(N), "--steps", str(T)]


def _run(tmp_path: Path, remote: bool) -> tuple[dict, dict]:
    ep = free_endpoint()
    env = {"DEEPTEAMS_PUBLISHER_CACHE": "2"}
    broker = Launched("broker", *SC, "--run", "rj", "--listen", ep, "--out", str(tmp_path / "cloud"),
                      "--period", "0.05", env=env)
    host = Launched("agent", *SC, "--ids", f"0-{N - 1}", "--run", "rj", "--connect", ep,
                    "--out", str(tmp_path / "host"), env=env)
    recorder = None
    try:
        jnl = tmp_path / "host" / "state" / "agent-0.jnl"
        wait_for(lambda: jnl.exists() and jnl.stat().st_size > 30 * 120, 60, "agent 0 at step 30")
        rec_env = {**env, **({} if remote else {"DEEPTEAMS_RECORDER_JOURNALS": "0"})}
        # Live, the recording cannot become complete (the caches lost the gap): its drain after
        # the stop waits out --finish-timeout before it turns to the journals. The stop and the
        # Reports come within it (3 s, not the default 10).
        recorder = Launched("record", "--run", "rj", "--connect", ep, "--until-stop", "--finish-timeout", "3",
                            "--out", str(tmp_path / "rec" / "run.mcap"), "--scenario", "example1-constrained",
                            "--n", str(N), "--steps", str(T),
                            "--report", str(tmp_path / "rec" / "report.json"), env=rec_env)
        rcode, _, rerr = recorder.wait(180)
        assert rcode == 0, rerr[-2000:]
        code, _, err = host.wait(120)
        assert code == 0, err[-2000:]
        bcode, _, berr = broker.wait(60)
        assert bcode == 0, berr[-2000:]
    finally:
        for p in (recorder, host, broker):
            if p is not None:
                p.close()
    report = json.loads((tmp_path / "rec" / "report.json").read_text())
    return report, analyze(tmp_path / "rec" / "run.mcap")


def test_without_the_journals_a_late_recorder_misses_what_it_did_not_hear(tmp_path: Path) -> None:
    report, _ = _run(tmp_path, remote=False)
    assert not report["complete"] and report["totals"]["missing"] > 0, report["totals"]


def test_a_late_recorder_takes_what_it_missed_from_the_journals_of_another_host(tmp_path: Path) -> None:
    report, a = _run(tmp_path, remote=True)
    assert report["complete"], report["totals"]
    remote = report["from_remote_journals"]
    assert remote["taken"] > 0 and remote["journals"] >= N and not remote["cut"], remote
    assert a["states_missing"] == 0 and a["consistency"]["violations"] == 0, a["consistency"]
    assert not (tmp_path / "rec" / "state").exists()  # nothing came from a disk of its own
