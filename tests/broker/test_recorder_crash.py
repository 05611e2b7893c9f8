"""A killed recorder loses nothing: real runs (deepteams run with the nemesis), real MCAP files.

Without the publishers' caches and the recorder's reading of the processes' journals (both
turned off through their environment variables) the same kill loses messages: the loss the
mechanism removes is real.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from broker_procs import run_cli

from deepteams.agents.processes import RECORDER_FINISH_ENV
from deepteams.broker.analysis import analyze
from deepteams.broker.recording.opening import JOURNAL_ENV
from deepteams.broker.recording.reader import read_messages
from deepteams.common.runtime.bus import CACHE_ENV
from deepteams.common.runtime.views import recording_report

pytestmark = pytest.mark.processes

N, T = 8, 30
NEMESIS = "kill-agent=3@5,kill-recorder@10"


def _run(out: Path, *extra: str, n: int = N, nemesis: str = NEMESIS, **env: str) -> dict:
    code, stdout, err = run_cli("run", "example1-constrained", "--n", str(n), "--steps", str(T),
                                "--period", "0.05", "--out", str(out), "--nemesis", nemesis, "--json",
                                "--no-progress", *extra, timeout=120, env=env)
    assert code == 0, err[-3000:]
    return json.loads(stdout)


def _log_lines(path: Path) -> list[str]:
    return [m.message["message"] for m in read_messages(path, topics=["/deepteams/log"])]


# Without caches and journals the recording cannot complete: its drain waits out its whole bound
# (10 s by default), long after the last message that could come has come.
LOSSY = {CACHE_ENV: "0", JOURNAL_ENV: "0", RECORDER_FINISH_ENV: "3"}


def test_without_caches_and_journal_a_recorder_kill_loses_messages(tmp_path: Path) -> None:
    summary = _run(tmp_path, **LOSSY)
    assert summary["status"] == "finished"
    assert summary["recording"]["missing"] > 0 and not summary["recording"]["complete"]
    res = analyze(tmp_path)
    assert res["missing"] == summary["recording"]["missing"]
    assert res["consistency"]["by_kind"]["missing"] > 0  # states absent from the history


def test_a_recorder_kill_loses_nothing_and_faults_are_log_lines(tmp_path: Path) -> None:
    summary = _run(tmp_path)
    assert summary["status"] == "finished"
    rec = summary["recording"]
    assert rec["segments"] == [str(tmp_path / "run.mcap"), str(tmp_path / "run.1.mcap")]
    assert rec["missing"] == 0 and rec["complete"], rec
    report = recording_report(tmp_path, 1)
    # The restarted recorder counted the whole run, got the caches' copies again and dropped them.
    # Its own count cannot tell a state that died with the killed agent (still in its send queue
    # at the SIGKILL: it never left the process) from one lost on the way; the summary can, from
    # the journals (``lost_with_killed_senders``), and such states are all it may lack.
    assert report["earlier"]["segments"] == [str(tmp_path / "run.mcap")]
    assert report["senders_unreported"] == []
    assert report["totals"]["missing"] == rec["lost_with_killed_senders"] <= 1, (report["totals"], rec)
    assert report["totals"]["duplicates"] > 0 and report["totals"]["conflicts"] == 0
    # The run directory's top holds what the user opens; state/ one journal per process.
    assert {p.name for p in tmp_path.iterdir()} == {"summary.json", "trajectory.npz", "run.mcap",
                                                     "run.1.mcap", "layout.json", "pids.json", "state"}
    assert len(list((tmp_path / "state").iterdir())) == N + 3
    res = analyze(tmp_path)
    assert res["missing"] == 0 and res["states_missing"] == 0 and res["complete"]
    assert res["consistency"]["violations"] == 0, res["consistency"]
    assert res["duplicates"] == 0 and res["messages"] == rec["written"]
    # Both faults, from the supervisor's journal, are lines of the new segment's log channel.
    lines = _log_lines(tmp_path / "run.1.mcap")
    assert any(s.startswith("[fault] agent crash of agent 3") for s in lines), lines
    assert any(s.startswith("[fault] recorder crash of recorder") for s in lines), lines

    # A segment holding everything again (as a restarted recorder that kept every copy would):
    # read once, counted as duplicates, no violation.
    shutil.copyfile(tmp_path / "run.mcap", tmp_path / "run.2.mcap")
    again = analyze(tmp_path)
    assert again["messages"] == res["messages"] and again["missing"] == 0
    assert again["duplicates"] == sum(1 for _ in _raw(tmp_path / "run.mcap"))
    assert again["consistency"]["violations"] == 0 and again["states_repeated"] == res["states_repeated"]


def _raw(path: Path):
    from deepteams.broker.replay import iter_raw

    return (s for s in iter_raw(path) if s.payload is not None)


@pytest.mark.parametrize("caches", [True, False], ids=["process-cache", "no-cache"])
def test_a_grouped_run_loses_nothing_to_a_recorder_kill(tmp_path: Path, caches: bool) -> None:
    """Groups keep their agents' samples in one process cache (common/runtime/cache.py) instead of an
    advanced publisher per key: a restarted recorder gets them all the same, and drops the
    copies it already has; without caches the same kill loses messages."""
    env = {} if caches else LOSSY
    summary = _run(tmp_path, "--agents-per-process", "10", n=40,
                   nemesis="kill-agent=13@5,kill-recorder@10", **env)
    assert summary["status"] == "finished"
    rec = summary["recording"]
    assert rec["segments"] == [str(tmp_path / "run.mcap"), str(tmp_path / "run.1.mcap")]
    report = recording_report(tmp_path, 1)
    if not caches:
        assert rec["missing"] > 0 and not rec["complete"]
        return
    assert rec["missing"] == 0 and rec["complete"], rec
    # At most the last state of each agent of the killed group died in its send queue.
    assert report["totals"]["missing"] == rec["lost_with_killed_senders"] <= 10, (report["totals"], rec)
    assert report["totals"]["duplicates"] > 0 and report["totals"]["conflicts"] == 0
    res = analyze(tmp_path)
    assert res["missing"] == 0 and res["states_missing"] == 0 and res["complete"]
    assert res["consistency"]["violations"] == 0, res["consistency"]
