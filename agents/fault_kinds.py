"""Fault kinds, one registry: what the supervisor does when one of its processes ends badly.

Each kind is one entry of :data:`KINDS`: which children it owns (by name), what the nemesis
injects for it (its items, parsed by :func:`deepteams.agents.faults.parse_nemesis` and aimed by
:meth:`deepteams.agents.faults.Nemesis.tick` through :data:`TARGETS`), how its exit is
detected and recovered (restart, removal from the team, or the run's failure) and the entry it
leaves in the summary's ``faults`` (:class:`deepteams.agents.faults.Faults`). The recorder is
not a child of the supervisor's table (it is stopped last, apart): :func:`recorder_exited`.

A new fault kind is one entry here (and its line in the summary through ``Faults``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from deepteams.agents.faults import RECORDER, SERVER, Faults, Nemesis
from deepteams.agents.processes import Children, first_id, ids_of, recover_segment
from deepteams.common.errors import ConfigError
from deepteams.common.runtime.journal import read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import resume_of
from deepteams.common.structures import TeamStructure
from deepteams.common.wire import Keys

__all__ = ["Supervised", "Kind", "KINDS", "on_exit", "reap", "recorder_exited", "last_step"]


@dataclass
class Supervised:
    """What the handlers need of a supervised run: its processes and how to start them again."""

    structure: TeamStructure
    out: Path
    faults: Faults
    nemesis: Nemesis | None
    children: Children
    removable: bool  # --on-loss continue, for a team that can go on without an agent
    consensus: bool = False
    remote_server: bool = False  # deepteams agent --ids: the cloud server runs on another host
    launch: dict[int, Callable[[], int]] = field(default_factory=dict)  # agent -> its restart
    launch_group: dict[str, Callable[[], int]] = field(default_factory=dict)  # "agents a-b" -> ...
    launch_server: Callable[[], int] | None = None
    launch_recorder: Callable[..., int] | None = None
    recorder: list[int] = field(default_factory=list)  # the recorders' pids, one per segment
    roll_recorder: bool = False  # the recorder is being rolled after a server restart

    def killed_at(self, *targets: int) -> float | None:
        """The nemesis's kill time of these targets (the earliest), if it did it."""
        if self.nemesis is None:
            return None
        times = [self.nemesis.killed_at.pop(t) for t in targets if t in self.nemesis.killed_at]
        return min(times, default=None)


@dataclass(frozen=True)
class Kind:
    """A kind of child: ``owns`` its names, ``exited`` handles its abnormal exit (a failure's
    text, or None when the run goes on)."""

    name: str
    owns: Callable[[Supervised, str], bool]
    exited: Callable[[Supervised, str, int], str | None]


def last_step(structure: TeamStructure, out: Path, i: int) -> int:
    """The last step agent i reported (its journal), -1 before its first report."""
    view = read_journal(RunDir(out).journal_of(i))
    run = view.run()
    r = resume_of(view, Keys(run), i, structure.shapes, structure.m) if run else None
    return -1 if r is None else r.step


def _failed(s: Supervised, name: str, code: int, kind: str, step: int | None, killed: float | None) -> str:
    """The run fails with this process (no restart left, or none possible in this mode): its
    fault entry (action ``run failed``) and the failure's text."""
    now = time.time()
    s.faults.entries.append({"kind": kind, "who": name, "step": step,
                             "detected_after_s": (now - killed) if killed is not None else None,
                             "recovered_after_s": None, "action": "run failed", "exit_code": code})
    s.faults.save()
    return f"{name} exited with code {code}"


def _server_exited(s: Supervised, name: str, code: int) -> str | None:
    if s.launch_server is None or not s.faults.may_restart(SERVER):
        return _failed(s, name, code, "server crash", None, s.killed_at(SERVER))
    s.faults.server_died(code, s.killed_at(SERVER))
    pid = s.launch_server()
    s.children.add(pid, name)
    s.faults.started("server", pid)
    if s.recorder and s.launch_recorder is not None:
        # Messages in flight through the killed router never reached the recorder: roll it
        # into a new segment (recorder_exited), whose subscription asks every publisher's
        # cache for what it missed.
        import contextlib
        import os
        import signal

        s.roll_recorder = True
        with contextlib.suppress(ProcessLookupError):
            os.kill(s.recorder[-1], signal.SIGKILL)
    return None


def _lose(s: Supervised, name: str, code: int) -> str | None:
    """Agent process ``name`` died for good: remove its agents from the team (None) or fail the
    run (the failure's text), recording the fault either way."""
    ids = ids_of(name)
    killed = s.killed_at(*ids)
    step = last_step(s.structure, s.out, ids[0])
    failure = f"{name} exited with code {code}"
    if s.removable:
        left = tuple(i for i in range(s.structure.n) if i not in s.faults.lost_agents | set(ids))
        try:
            for p in range(len(s.structure.sc.phase_starts)):
                s.structure.check_team(p, left)
        except ConfigError as exc:
            failure += f"; it is lost for good and the team cannot go on without it: {exc}"
        else:
            s.faults.lost(ids, code, step, killed, name)
            return None
    s.faults.agent_died(ids[0], code, step, killed, "run failed")
    s.faults.entries[-1]["who"] = name
    s.faults.save()
    return failure


def _group_exited(s: Supervised, name: str, code: int) -> str | None:
    first = first_id(name)
    if not s.faults.may_restart(first):  # its restarts are used up: a permanent loss
        return _lose(s, name, code)
    if name not in s.launch_group:  # predicted mode: no server to rejoin after registration
        return _failed(s, name, code, "agent crash", last_step(s.structure, s.out, first),
                       s.killed_at(*ids_of(name)))
    ids = ids_of(name)
    s.faults.agent_died(first, code, last_step(s.structure, s.out, first), s.killed_at(*ids), "restarted")
    s.faults.entries[-1]["who"] = name
    s.faults.save()
    pid = s.launch_group[name]()
    s.children.add(pid, name)
    for j in ids:
        s.faults.started("agent", pid, j, write=False)
    s.faults.write()
    return None


def _agent_exited(s: Supervised, name: str, code: int) -> str | None:
    i = first_id(name)
    server_up = s.consensus or s.remote_server or "server" in s.children.pids.values()
    if i in s.launch and s.faults.may_restart(i) and server_up:
        s.faults.agent_died(i, code, last_step(s.structure, s.out, i), s.killed_at(i), "restarted")
        pid = s.launch[i]()
        s.children.add(pid, name)
        s.faults.started("agent", pid, i)
        return None
    if not s.faults.may_restart(i):  # its restarts are used up: a permanent loss
        return _lose(s, name, code)
    # Predicted mode (nothing to rejoin), or no server up to take a restarted agent back.
    return _failed(s, name, code, "agent crash", last_step(s.structure, s.out, i), s.killed_at(i))


KINDS: tuple[Kind, ...] = (
    Kind("server", lambda s, name: name == "server", _server_exited),
    Kind("group", lambda s, name: name.startswith("agents "), _group_exited),
    Kind("agent", lambda s, name: name.startswith("agent "), _agent_exited),
)


def on_exit(s: Supervised, name: str, code: int) -> str | None:
    """Child ``name`` exited with ``code`` != 0: its kind's handler (a failure's text, or None).
    A run directory that can no longer be written ends the run, naming the path and the cause:
    a restart would fail the same way."""
    broken = RunDir(s.out).unwritable()
    if broken is not None:
        return f"{name} exited with code {code}; the run cannot go on: {broken}"
    for kind in KINDS:
        if kind.owns(s, name):
            return kind.exited(s, name, code)
    return f"{name} exited with code {code}"


def reap(s: Supervised) -> str | None:
    """The children that exited since the last call, each handled by its kind, and the fault
    log's own state: a failure's text when the run cannot go on, else None."""
    failure = None
    for name, code in s.children.reap():
        if code != 0 and failure is None:
            failure = on_exit(s, name, code)
    if failure is None and s.faults.io_error is not None:
        failure = f"the run cannot go on: {s.faults.io_error}"
    return failure


def recorder_exited(s: Supervised, run_dir: RunDir) -> str | None:
    """The recorder of the last segment exited (killed, or rolled after a server restart): its
    file recovered, a new recorder into the next segment. A failure's text when the run cannot
    go on (its directory can no longer be written)."""
    if s.launch_recorder is None or not s.faults.may_restart(RECORDER):
        return None
    broken = run_dir.unwritable()
    if broken is not None:
        return f"the recorder exited; the run cannot go on: {broken}"
    killed = s.killed_at(RECORDER)
    segment = len(s.recorder)
    detected = time.time()  # before the killed file's recovery, which takes a while
    s.faults.recorder_died(killed, recover_segment(run_dir.segment(segment - 1)),
                           detected_at=detected, rolled=s.roll_recorder)
    s.roll_recorder = False
    s.recorder.append(s.launch_recorder(segment=segment))
    s.faults.recorder_ready()  # it has subscribed: nothing published from now on is missed
    s.faults.started("recorder", s.recorder[-1])
    return None
