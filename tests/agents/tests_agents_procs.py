"""Helpers for system tests that start real processes (their own session, always cleaned up)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

CLI = [sys.executable, "-m", "deepteams.agents.cli"]


def session_members(sid: int) -> list[int]:
    """PIDs of live processes in session ``sid`` (the session of a start_new_session child)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(entry))
    return out


class Launched:
    """A ``deepteams`` command in its own session; ``close()`` kills whatever is left."""

    def __init__(self, *args: str, env: dict | None = None, cwd: Path | None = None) -> None:
        self.proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True, cwd=cwd,
                                     env={**os.environ, **(env or {})})
        self.sid = self.proc.pid

    def wait(self, timeout: float) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err

    def children(self) -> list[int]:
        return [p for p in session_members(self.sid) if p != self.sid]

    def leftovers(self, grace: float = 3.0) -> list[int]:
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            left = session_members(self.sid)
            if not left:
                return []
            time.sleep(0.05)
        return session_members(self.sid)

    def close(self) -> None:
        for pid in session_members(self.sid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def run_json(*args: str, timeout: float = 240) -> dict:
    launched = Launched(*args, "--json")
    try:
        code, out, err = launched.wait(timeout)
        assert code == 0, err[-2000:]
        assert launched.leftovers() == []
        summary = json.loads(out)
    finally:
        launched.close()
    check_recording(summary)
    return summary


def check_recording(summary: dict) -> None:
    """Every recorded run a test makes is read back by ``deepteams analyze``'s own count (from
    the file, not the recorder's bookkeeping): what the recorder says it wrote is there."""
    rec = summary.get("recording")
    if not rec or summary.get("status") != "finished" or not rec.get("complete"):
        return
    from deepteams.broker.analysis import analyze

    res = analyze(summary["run_dir"])
    assert (res["messages"], res["missing"], res["malformed"]) == (rec["written"], 0, 0), \
        (res["messages"], res["missing"], res["malformed"], rec)


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")
