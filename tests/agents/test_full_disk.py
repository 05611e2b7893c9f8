"""A run directory that fills up mid-run (a real tmpfs of 400 KiB, mounted by the test): the
run ends at once with one line naming the path and the cause, --json still prints the summary,
no process is left, nothing half-written stays. Before: the supervisor restarted the recorder
into the full disk, waited 30 s, failed with "the recorder did not subscribe within 30 s", and
--json printed nothing."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from tests_agents_procs import Forked

pytestmark = pytest.mark.processes


@pytest.fixture
def small_disk(tmp_path: Path):
    if os.geteuid() != 0:
        pytest.fail("this test mounts a tmpfs: run the suite as root (the README says so)")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], check=True)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_run_directory_ends_the_run_with_its_summary_and_the_cause(small_disk: Path) -> None:
    out = small_disk / "r"
    run = Forked("run", "example1-constrained", "--n", "4", "--steps", "3000", "--out", str(out),
                   "--json", "--no-progress")
    try:
        code, stdout, err = run.wait(120)
        assert run.leftovers() == []
    finally:
        run.close()
    assert code == 1, err[-2000:]
    summary = json.loads(stdout)
    assert summary["status"] == "failed"
    assert str(out) in summary["error"] and "no space left" in summary["error"].lower(), summary["error"]
    assert "Traceback" not in err and "did not subscribe" not in err, err[-2000:]
    assert not list(out.rglob("*.tmp"))
