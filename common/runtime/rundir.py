"""The run directory: every path of a run, spelled once.

At the top only what the user opens: ``summary.json``, ``trajectory.npz``, ``run.mcap`` (and
``run.<k>.mcap``, the segments of restarted recorders), ``layout.json`` and ``pids.json``.
Everything a restart needs is under ``state/``, one journal per process
(:mod:`deepteams.common.runtime.journal`): ``agent-<i>.jnl``, ``agents-<a>-<b>.jnl`` (a group of
``--agents-per-process``), ``server.jnl``, ``recorder.jnl``, ``supervisor.jnl``.

The supervisor owns the directory for the run's life: :meth:`RunDir.claim` takes an exclusive
lock on its journal (held by the open file, so the kernel lets go when the run's processes are
gone, and a dead run's lock is taken over), and a second run in the same directory is refused.

>>> d = RunDir("logs/r1")
>>> str(d.segment(0)), str(d.segment(2)), str(d.agent(3)), str(d.group([4, 5, 6]))
('logs/r1/run.mcap', 'logs/r1/run.2.mcap', 'logs/r1/state/agent-3.jnl', 'logs/r1/state/agents-4-6.jnl')
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Sequence
from pathlib import Path

from deepteams.common.errors import ConfigError

__all__ = ["RunDir", "STATE", "SUMMARY", "TRAJECTORY", "PIDS", "LAYOUT", "RECORDING"]

STATE = "state"
SUMMARY = "summary.json"
TRAJECTORY = "trajectory.npz"
PIDS = "pids.json"
LAYOUT = "layout.json"
RECORDING = "run.mcap"


class RunDir:
    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.state = self.root / STATE
        self.summary = self.root / SUMMARY
        self.trajectory = self.root / TRAJECTORY
        self.pids = self.root / PIDS
        self.layout = self.root / LAYOUT
        self.server = self.state / "server.jnl"
        self.recorder = self.state / "recorder.jnl"
        self.supervisor = self.state / "supervisor.jnl"
        self.certs = self.root / "certs"  # a --secure run's own CA and certificates (when made)
        self._lock_fd: int | None = None

    def segment(self, k: int) -> Path:
        """The recording's k-th segment: ``run.mcap``, then ``run.1.mcap``, ..."""
        return self.root / ("run.mcap" if k == 0 else f"run.{k}.mcap")

    def segments(self) -> list[Path]:
        """The segments present, in order (stopping at the first gap)."""
        out, k = [], 0
        while self.segment(k).exists():
            out.append(self.segment(k))
            k += 1
        return out

    def agent(self, i: int) -> Path:
        return self.state / f"agent-{i}.jnl"

    def group(self, ids: Sequence[int]) -> Path:
        """The journal of the process running ``ids`` (one agent: :meth:`agent`)."""
        ids = list(ids)
        return self.agent(ids[0]) if len(ids) == 1 else self.state / f"agents-{ids[0]}-{ids[-1]}.jnl"

    def journal_of(self, i: int) -> Path:
        """The journal holding agent i's records (its own, or its group's)."""
        own = self.agent(i)
        if own.exists():
            return own
        for f in self.state.glob("agents-*-*.jnl") if self.state.is_dir() else []:
            a, _, b = f.stem.removeprefix("agents-").partition("-")
            if a.isdigit() and b.isdigit() and int(a) <= i <= int(b):
                return f
        return own

    def journals(self) -> list[Path]:
        return sorted(self.state.glob("*.jnl")) if self.state.is_dir() else []

    def is_legacy(self) -> bool:
        """A run directory of the layout before ``state/`` (its files at the top and in agents/)."""
        old = (self.root / "agents").is_dir() or (self.root / "faults.json").exists()
        return old and not self.state.is_dir()

    def unwritable(self, reserve: int = 256 * 1024) -> str | None:
        """Why a run cannot go on writing here (the folder gone or read-only, less than
        ``reserve`` bytes free), naming the path; None when it can."""
        try:
            st = os.statvfs(self.root)
        except OSError as exc:
            return f"{self.root}: {exc.strerror or exc}"
        if not os.access(self.root, os.W_OK) or not os.access(self.state, os.W_OK):
            return f"{self.root}: not writable"
        if st.f_bavail * st.f_frsize < reserve:
            return f"{self.root}: no space left on device ({st.f_bavail * st.f_frsize} bytes free)"
        return None

    # -- ownership
    def claim(self) -> None:
        """Own the directory for this run (an exclusive lock on the supervisor's journal, kept
        by this process and the children it forks); ConfigError naming the directory and the
        holder's pid if another live run has it."""
        self.state.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.supervisor, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ConfigError("--out", f"the run directory {self.root} is in use by another run "
                                       f"(pid {self._holder()}); choose another --out or --run") from None
        self._lock_fd = fd

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def _holder(self) -> str:
        """The pid of the run that holds the directory: its journal's start record says it."""
        from deepteams.common.runtime.journal import START, read_journal

        records = read_journal(self.supervisor).records
        if records and records[0].kind == START:
            try:
                return str(int(json.loads(records[0].body)["pid"]))
            except (ValueError, KeyError, TypeError):
                pass
        return "unknown"

    def ended(self) -> str | None:
        """How the run of this directory ended, as the files say: None with a summary (it says
        it); else whether its supervisor is still running (it holds the directory) or vanished
        without a summary (killed with SIGKILL, or a crash). For ``deepteams analyze``."""
        if self.summary.exists() or not self.supervisor.exists():
            return None
        holder = self._holder()
        try:
            fd = os.open(self.supervisor, os.O_RDONLY)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return f"still running (supervisor pid {holder})"
        finally:
            os.close(fd)
        return (f"the supervisor (pid {holder}) vanished without a summary: killed (SIGKILL) or "
                "crashed; the recording and the journals hold what the run did")

    def clear_state(self) -> None:
        """A fresh run in this directory: an earlier run's journals go (the lock stays)."""
        for f in self.journals():
            if f != self.supervisor:
                f.unlink(missing_ok=True)
        if self.supervisor.exists():
            os.truncate(self.supervisor, 0)
