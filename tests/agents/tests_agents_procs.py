"""Helpers for system tests that start real processes (their own session, always cleaned up)."""

from __future__ import annotations

import atexit
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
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


def kill_session(sid: int) -> None:
    """SIGKILL every process still in session ``sid`` (one the test started)."""
    for pid in session_members(sid):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def session_leftovers(sid: int, grace: float = 3.0) -> list[int]:
    """The processes still in session ``sid`` after ``grace`` seconds ([] as soon as none is)."""
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline:
        if not session_members(sid):
            return []
        time.sleep(0.05)
    return session_members(sid)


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
        return session_leftovers(self.sid, grace)

    def close(self) -> None:
        kill_session(self.sid)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


class _Launcher:
    """forked_cli.py: the process that forks each :class:`Forked` command (started at its first
    use, again if it died); it ends with this process (its stdin closes)."""

    proc: subprocess.Popen | None = None
    lines: queue.SimpleQueue

    @classmethod
    def start(cls, job: dict) -> int:
        if cls.proc is None or cls.proc.poll() is not None:
            cls.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("forked_cli.py"))],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                        bufsize=1)
            cls.lines = queue.SimpleQueue()
            threading.Thread(target=cls._read, args=(cls.proc, cls.lines), daemon=True).start()
        assert cls.proc.stdin is not None
        cls.proc.stdin.write(json.dumps(job) + "\n")
        cls.proc.stdin.flush()
        line = cls.next_line(60)
        assert line is not None and line.startswith("started "), f"forked_cli.py: {line!r}"
        return int(line.split()[1])

    @classmethod
    def stop(cls) -> None:
        if cls.proc is not None:
            cls.proc.kill()  # our own child, by its handle
            cls.proc.wait(timeout=10)
            cls.proc = None

    @classmethod
    def close(cls) -> None:
        """At exit: its stdin closed, it ends (killed if it does not within 10 s)."""
        if cls.proc is not None and cls.proc.poll() is None:
            assert cls.proc.stdin is not None
            cls.proc.stdin.close()
            try:
                cls.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                cls.stop()

    @staticmethod
    def _read(proc: subprocess.Popen, lines: queue.SimpleQueue) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line.strip())
        lines.put(None)

    @classmethod
    def next_line(cls, timeout: float) -> str | None:
        try:
            return cls.lines.get(timeout=max(timeout, 0.01))
        except queue.Empty:
            return None


atexit.register(_Launcher.close)


class Forked:
    """``deepteams ARGS`` as a fork of forked_cli.py (a fresh process with the modules of
    ``deepteams run`` imported, as ``deepteams study`` runs its real runs), in a session of its
    own: :class:`Launched`'s ``wait``, ``leftovers`` and ``close``, without a new interpreter."""

    def __init__(self, *args: str, env: dict | None = None, cwd: Path | None = None) -> None:
        import tempfile

        self.dir = Path(tempfile.mkdtemp(prefix="deepteams-cli-"))  # its stdout and stderr
        self.pid = self.sid = _Launcher.start({"argv": list(args), "env": {**os.environ, **(env or {})},
                                               "cwd": str(cwd or os.getcwd()), "dir": str(self.dir)})
        self.returncode: int | None = None

    def wait(self, timeout: float) -> tuple[int, str, str]:
        deadline = time.monotonic() + timeout
        while self.returncode is None:
            line = _Launcher.next_line(deadline - time.monotonic())
            if line is None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(["deepteams"], timeout)
            assert line is not None, "forked_cli.py ended"
            word, pid, code = line.split()
            assert (word, int(pid)) == ("exited", self.pid), line
            self.returncode = int(code)
        return (self.returncode, (self.dir / "stdout").read_text(), (self.dir / "stderr").read_text())

    def leftovers(self, grace: float = 3.0) -> list[int]:
        return session_leftovers(self.sid, grace)

    def close(self) -> None:
        kill_session(self.sid)
        try:
            if self.returncode is None:
                self.wait(10)
        except BaseException:
            _Launcher.stop()  # out of step with its answers: the next command gets a new one
            raise
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)


def cli(*args: str, timeout: float = 120, env: dict | None = None,
        cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``deepteams ARGS`` to its end (a :class:`Forked` command, whatever it left killed), as
    ``subprocess.run([*CLI, *args], capture_output=True, text=True)`` would give it."""
    launched = Forked(*args, env=env, cwd=cwd)
    try:
        code, out, err = launched.wait(timeout)
    finally:
        launched.close()
    return subprocess.CompletedProcess([*CLI, *args], code, out, err)


def run_json(*args: str, timeout: float = 240) -> dict:
    """``deepteams ARGS --json`` (a :class:`Forked` command) must exit 0 and leave no process
    behind; its summary, whose recording is read back (:func:`check_recording`)."""
    launched = Forked(*args, "--json")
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
