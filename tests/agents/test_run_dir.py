"""A run owns its run directory: a second run in it is refused at once (exit 2, naming the
directory and the holder's pid) and the first finishes complete; a dead run's lock is taken over.

Before (the same commands on the code without the lock): both runs said ``finished``,
``complete: true``, while the MCAP was corrupt and the checkpoints interleaved both runs' records.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
from tests_agents_procs import Forked, Launched, cli, run_json, wait_for

from deepteams.broker.analysis import analyze
from deepteams.common.runtime.rundir import RunDir

pytestmark = pytest.mark.processes

SLOW = ["run", "example1-constrained", "--n", "4", "--steps", "150", "--period", "0.02", "--no-progress"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_second_run_in_the_same_directory_is_refused_and_the_first_is_intact(tmp_path: Path) -> None:
    first = Launched(*SLOW, "--out", str(tmp_path), "--json")
    try:
        wait_for(lambda: (tmp_path / "pids.json").exists(), 60, "the first run's pids.json")
        second = Forked(*SLOW, "--out", str(tmp_path), "--json")  # a fork: refused within ~0.3 s
        try:
            code, _, err = second.wait(60)
        finally:
            second.close()
        assert code == 2, err
        assert str(tmp_path) in err and f"pid {first.proc.pid}" in err, err
        assert first.proc.poll() is None  # still running: nothing of it was touched
        assert RunDir(tmp_path).ended() == f"still running (supervisor pid {first.proc.pid})"
        code, out, err = first.wait(240)
        assert code == 0, err[-2000:]
    finally:
        first.close()
    summary = json.loads(out)
    assert summary["status"] == "finished" and summary["recording"]["complete"], summary.get("recording")
    res = analyze(tmp_path)
    assert res["complete"] and res["consistency"]["violations"] == 0
    # Once it is over, the directory is free again.
    again = run_json("run", "example1-constrained", "--n", "4", "--steps", "10", "--out", str(tmp_path))
    assert again["status"] == "finished" and again["run"] != summary["run"]


def test_a_dead_runs_lock_is_taken_over(tmp_path: Path) -> None:
    dead = Launched(*SLOW, "--out", str(tmp_path))
    try:
        wait_for(lambda: (tmp_path / "state" / "agent-0.jnl").exists(), 60, "the run's first state")
        os.kill(dead.proc.pid, signal.SIGKILL)  # the supervisor dies; its children follow it
        dead.proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while dead.children() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert dead.children() == []
    finally:
        dead.close()
    assert not _alive(dead.proc.pid)
    # deepteams analyze says why the run ended (before: nothing did).
    ended = analyze(tmp_path)["run_ended"]
    assert ended is not None and "vanished" in ended and str(dead.proc.pid) in ended, ended
    summary = run_json("run", "example1-constrained", "--n", "4", "--steps", "10", "--out", str(tmp_path))
    assert summary["status"] == "finished" and summary["recording"]["complete"]
    assert analyze(tmp_path)["run_ended"] is None  # its summary says how it ended


@pytest.mark.parametrize("run_id", ["..", "../escape", "a/b", "*", "**", "x" * 300, "-x"])
def test_a_run_id_that_is_not_one_word_is_refused_before_anything_is_created(run_id: str,
                                                                              tmp_path: Path) -> None:
    """Before: ``..`` wrote the run into the current directory, ``../escape`` outside logs/,
    ``a/b`` nested folders, ``*`` failed after the fork with folders left, 300 characters died
    with an ENAMETOOLONG traceback."""
    cwd = tmp_path / "here"
    cwd.mkdir()
    launched = Launched("run", "example1", "--n", "2", "--steps", "3", "--run", run_id, "--no-progress",
                        cwd=cwd)
    try:
        code, _, err = launched.wait(60)
    finally:
        launched.close()
    assert code == 2 and "--run" in err and "Traceback" not in err, err
    assert [p.name for p in tmp_path.rglob("*")] == ["here"]  # nothing made, here or above


@pytest.mark.parametrize("bad", [["--nemesis", "bogus"], ["--nemesis", "kill-agent=7@2"], ["--listen", "foo"],
                                 ["--mode", "consensus", "--topology", "geometric", "--rounds", "3"]],
                         ids=["nemesis", "nemesis-agent", "listen", "topology"])
def test_a_refused_command_leaves_an_earlier_runs_journals(tmp_path: Path, bad: list[str]) -> None:
    """A run in an old --out clears the earlier run's journals, which for a run killed with
    SIGKILL are its only record. That happened before the endpoint, topology and nemesis were
    checked: a command refused for a typo (exit 2) took the killed run's journals with it."""
    summary = run_json("run", "example1-constrained", "--n", "4", "--steps", "5", "--no-record",
                       "--out", str(tmp_path))
    assert summary["status"] == "finished"
    (tmp_path / "summary.json").unlink()  # as a run killed with SIGKILL leaves it
    before = {p.name: p.read_bytes() for p in RunDir(tmp_path).journals()}
    assert len(before) >= 5, sorted(before)
    p = cli("run", "example1-constrained", "--n", "4", "--steps", "5", "--no-record",
            "--out", str(tmp_path), *bad)
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr, p.stderr
    assert {p.name: p.read_bytes() for p in RunDir(tmp_path).journals()} == before


def test_a_broker_keeps_a_finished_runs_outputs_and_says_why_it_failed(tmp_path: Path) -> None:
    """`deepteams broker --out` of a finished run replaced its summary, trajectory and server
    journal with an empty "failed" result; and a broker whose run failed exited 1 saying
    nothing (the reason only in summary.json)."""
    done = tmp_path / "done"
    run_json("run", "example1", "--n", "3", "--steps", "3", "--no-record", "--out", str(done))
    kept = {p.name: p.read_bytes() for p in done.iterdir() if p.is_file()}
    p = cli("broker", "example1", "--run", "rb", "--out", str(done), "--register-timeout", "1")
    assert p.returncode == 2 and "finished run" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert {q.name: q.read_bytes() for q in done.iterdir() if q.is_file()} == kept
    p = cli("broker", "example1", "--run", "rb", "--out", str(tmp_path / "new"), "--register-timeout", "1")
    assert p.returncode == 1 and "registration timed out" in p.stderr, p.stderr
