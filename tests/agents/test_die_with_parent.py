"""A supervisor killed with SIGKILL leaves no agents behind: fork_child's children ask the kernel
for a SIGTERM when their parent dies (PR_SET_PDEATHSIG), and exit at once if it died before they
asked (here the request waits until it has died: without that check the child lives on); a
plain fork's children keep running."""

from __future__ import annotations

import os
import signal
import sys
import time

import pytest

from deepteams.agents import processes
from deepteams.agents.processes import fork_child

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")


def _alive(pid: int) -> bool:
    """Running, not a zombie waiting for the reaper."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _orphan(defended: bool, wait_s: float) -> tuple[int, bool]:
    """A middle process forks a sleeping child and is then SIGKILLed; returns the child's pid
    and whether it was still alive after ``wait_s`` (at most)."""
    r, w = os.pipe()
    middle = os.fork()
    if middle == 0:
        try:
            os.close(r)

            def sleeper() -> int:
                time.sleep(60)
                return 0

            if defended:
                # The child asks for the signal only once this middle process is dead (the race
                # made certain): it reads a pipe whose other end only the middle holds.
                gate_r, gate_w = os.pipe()
                real = processes._PRCTL

                def late_prctl(*args):
                    os.close(gate_w)
                    os.read(gate_r, 1)  # EOF: the middle has died
                    return real(*args)

                processes._PRCTL = late_prctl
                child = fork_child(sleeper, [w])
                os.close(gate_r)
            else:
                child = os.fork()
                if child == 0:
                    time.sleep(60)
                    os._exit(0)
            os.write(w, f"{child}\n".encode())
            time.sleep(60)
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r) as f:
        child = int(f.readline())
    os.kill(middle, signal.SIGKILL)
    os.waitpid(middle, 0)
    deadline = time.monotonic() + wait_s
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    return child, _alive(child)


def test_a_plain_forks_child_outlives_its_killed_parent() -> None:
    child, alive = _orphan(defended=False, wait_s=1.0)
    try:
        assert alive  # the harm: an orphan that keeps running
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)


def test_fork_childs_child_dies_with_its_killed_parent() -> None:
    child, alive = _orphan(defended=True, wait_s=5.0)
    if alive:
        os.kill(child, signal.SIGKILL)
    assert not alive
