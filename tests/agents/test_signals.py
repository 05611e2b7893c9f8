"""A run ended by a signal finishes like Ctrl-C: its summary written (``interrupted``, which
signal), its recording closed, exit 128 + the signal. Before: SIGTERM exited 130, SIGHUP (a
closed terminal or ssh session) 129 with no summary (its children died of the hang-up)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
from tests_agents_procs import Launched, wait_for

from deepteams.broker.recording.reader import read_messages

pytestmark = pytest.mark.processes

SLOW = ["run", "example1-constrained", "--n", "4", "--steps", "400", "--period", "0.02", "--no-progress"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT], ids=lambda s: s.name)
def test_a_signal_ends_the_run_with_its_summary_and_128_plus_the_signal(sig, tmp_path: Path) -> None:
    run = Launched(*SLOW, "--out", str(tmp_path))
    try:
        wait_for(lambda: (tmp_path / "state" / "server.jnl").exists() and run.children(), 60, "the run")
        wait_for(lambda: (tmp_path / "state" / "agent-0.jnl").exists(), 60, "agent 0's first state")
        # The whole process group, as a terminal's hang-up (or a Ctrl-C) reaches it.
        os.killpg(run.proc.pid, sig)
        code, _, err = run.wait(120)
        assert run.leftovers() == []
    finally:
        run.close()
    assert code == 128 + sig, err[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == sig.name
    assert sum(1 for _ in read_messages(tmp_path / "run.mcap")) > 0  # a finished, readable file
