"""Every fault that ends a run is in the summary's ``faults`` (before: a predicted-mode agent
killed, which cannot be restarted, failed the run with an empty ``faults``)."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from tests_agents_procs import Forked

pytestmark = pytest.mark.processes


def test_a_predicted_mode_agent_crash_that_fails_the_run_is_a_fault_entry(tmp_path: Path) -> None:
    import json

    run = Forked("run", "example1-constrained", "--n", "4", "--steps", "30", "--mode", "predicted",
                   "--nemesis", "kill-agent=2@5", "--out", str(tmp_path), "--json", "--no-progress")
    try:
        code, out, err = run.wait(120)
    finally:
        run.close()
    assert code == 1, err[-2000:]
    summary = json.loads(out)
    assert summary["status"] == "failed" and summary["error"] == f"agent 2 exited with code {-signal.SIGKILL}"
    (entry,) = summary["faults"]
    assert (entry["kind"], entry["who"], entry["action"], entry["exit_code"]) == \
        ("agent crash", "agent 2", "run failed", -signal.SIGKILL)
    # Timed from the nemesis's kill; its step is the last state it journaled (in predicted mode
    # each agent steps on its own, so that may be behind agent 0's step 5 that set the kill off).
    assert entry["detected_after_s"] is not None and entry["step"] <= 29
