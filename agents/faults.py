"""Faults of a supervised run: the process table, the fault log, restarts and the nemesis.

``RUN_DIR/pids.json`` is rewritten atomically whenever a process starts or restarts:
``{"supervisor": pid, "server": pid, "recorder": pid, "agents": {"0": pid, ...}}`` (no
``server`` in consensus mode). Every detected fault becomes one entry of the summary's
``faults`` list: ``{"kind", "who", "step", "detected_after_s", "recovered_after_s", "action"}``;
the supervisor's journal (``RUN_DIR/state/supervisor.jnl``, the fact ``faults``) holds that list
as it grows (appended at every change), for the recorder, which writes each entry into the
recording as a ``foxglove.Log`` event, and for ``deepteams analyze``.

Permanent loss: an agent that dies with its restarts used up is, with ``--on-loss continue``,
an ``agent crash`` entry with action ``removed``: :meth:`Faults.lost` tells the cloud server
(the supervisor's fact ``lost``, broker/losses.py) and the entry is closed (``recovered_after_s``,
``removed_from_step``) once the server has removed it from the team (its fact ``removed``).
With ``--on-loss fail`` the entry's action is ``run failed`` and the run fails.

The nemesis injects faults for users' own fault studies, seeded and by step (the run's
progress as the supervisor sees it). Its SPEC is a comma-separated list of items:

* ``seed=N`` — the seed of the random choices (default 0);
* ``kill-agents=K`` — SIGKILL K distinct agents, each at a random step in 1..T-2;
* ``kill-agent=I@S`` — SIGKILL agent I when step S is reached;
* ``pause-agent=I@S:SECONDS`` — SIGSTOP agent I at step S, SIGCONT it SECONDS later;
* ``kill-server@S`` — SIGKILL the cloud server when step S is reached (broadcast mode);
* ``kill-recorder@S`` — SIGKILL the recorder when step S is reached.

>>> [(e.step, e.action, e.target) for e in parse_nemesis("kill-agent=3@5,pause-agent=1@2:0.5", 8, 20)]
[(2, 'pause', 1), (5, 'kill', 3)]
>>> parse_nemesis("kill-agent=9@5", 8, 20)
Traceback (most recent call last):
...
deepteams.common.errors.ConfigError: --nemesis: kill-agent=9@5: agent 9 is not in 0..7
"""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepteams.broker.losses import read_removed, write_lost
from deepteams.common.errors import ConfigError
from deepteams.common.runtime.files import replace_text
from deepteams.common.runtime.journal import Journal
from deepteams.common.runtime.rundir import RunDir

__all__ = ["Faults", "NemesisEvent", "parse_nemesis", "Nemesis", "SERVER", "RECORDER", "TARGETS"]

SERVER, RECORDER = -1, -2
"""The nemesis's targets that are not agents (and their keys in :attr:`Faults.restarted`); the
nemesis log names them by these numbers (``"agent": -1``). Not wire senders: on the wire -2
is the supervisor (deepteams.common.wire.SUPERVISOR)."""

TARGETS = {SERVER: "server", RECORDER: "recorder"}
"""Target -> the name of its process in the pid table :meth:`Nemesis.tick` is given."""


class Faults:
    """The process table and the fault log of one run."""

    def __init__(self, out: Path, restarts: int, run: str = "") -> None:
        self.out, self.restarts = out, restarts
        self.dir = RunDir(out)
        self.io_error: str | None = None  # why the run directory could not be written
        # The supervisor's journal: the fault log and the agents lost for good (facts).
        self.journal = Journal(self.dir.supervisor, run, fresh=False)
        self.entries: list[dict] = []
        self.pids: dict = {"supervisor": os.getpid(), "agents": {}}
        self.restarted: dict[int, int] = {}  # agent -> restarts so far
        self.open: dict[int, tuple[dict, float, int]] = {}  # agent -> (entry, restart time, ckpt size)
        self.server_open: tuple[dict, float] | None = None
        self.recorder_open: tuple[dict, float] | None = None
        self.lost_agents: set[int] = set()  # lost for good, removed from the team by the server
        self.removal_open: dict[int, tuple[dict, float]] = {}  # agent -> (entry, time declared)

    def started(self, role: str, pid: int, agent: int | None = None, *, write: bool = True) -> None:
        if agent is None:
            self.pids[role] = pid
        else:
            self.pids["agents"][str(agent)] = pid
        if write:
            self.write()

    def write(self) -> None:
        try:
            replace_text(self.dir.pids, json.dumps(self.pids))
        except OSError as exc:  # a full disk: the run ends (the supervisor checks io_error)
            self.io_error = f"{self.dir.pids}: {exc.strerror or exc}"

    def save(self) -> None:
        """The entries so far, the fact ``faults`` of the supervisor's journal (at every change;
        the recorder logs them, deepteams analyze reads them)."""
        self.journal.fact("faults", json.dumps(self.entries).encode())
        self.journal.flush()
        if self.journal.failed is not None:
            self.io_error = self.journal.failed

    def may_restart(self, agent: int) -> bool:
        return self.restarted.get(agent, 0) < self.restarts

    def agent_died(self, agent: int, code: int, step: int, killed_at: float | None, action: str) -> dict:
        """Record agent ``agent``'s abnormal exit (code) at ``step`` (its last report), found now;
        ``killed_at``: the nemesis's kill time if it did it, else the last sign of life (its
        journal's last write) bounds the delay from above."""
        now = time.time()
        ckpt = self.dir.journal_of(agent)
        last_seen = ckpt.stat().st_mtime if ckpt.exists() else None
        since = killed_at if killed_at is not None else last_seen
        entry = {"kind": "agent crash", "who": f"agent {agent}", "step": step,
                 "detected_after_s": (now - since) if since is not None else None,
                 "recovered_after_s": None, "action": action, "exit_code": code}
        self.entries.append(entry)
        if action == "restarted":
            self.restarted[agent] = self.restarted.get(agent, 0) + 1
            self.open[agent] = (entry, now, ckpt.stat().st_size if ckpt.exists() else 0)
        self.save()
        return entry

    def lost(self, agents: list[int], code: int, step: int, killed_at: float | None, who: str) -> None:
        """``agents`` (one process) died with their restarts used up: they leave the team. The
        cloud server removes them from the earliest step it has not broadcast (a new phase)."""
        first = agents[0]
        entry = self.agent_died(first, code, step, killed_at, "removed")
        entry["who"] = who
        self.lost_agents |= set(agents)
        write_lost(self.journal, self.lost_agents)
        now = time.time()
        for i in agents:
            self.removal_open[i] = (entry, now)
        self.save()

    def server_died(self, code: int, killed_at: float | None) -> None:
        """The cloud server exited abnormally: it is restarted; recovered at the next step."""
        now = time.time()
        entry = {"kind": "server crash", "who": "server", "step": None,
                 "detected_after_s": (now - killed_at) if killed_at is not None else None,
                 "recovered_after_s": None, "action": "restarted", "exit_code": code}
        self.entries.append(entry)
        self.restarted[SERVER] = self.restarted.get(SERVER, 0) + 1
        self.server_open = (entry, now)
        self.save()

    def recorder_died(self, killed_at: float | None, recovered: dict,
                      detected_at: float | None = None, rolled: bool = False) -> None:
        """The recorder exited (seen at ``detected_at``): it is restarted into a new segment, its
        file recovered; the recovery time counts from its detection. ``rolled``: the supervisor
        ended it itself after a server restart (a ``recorder roll``, not a fault of its own)."""
        now = detected_at if detected_at is not None else time.time()
        self.entries.append({"kind": "recorder roll" if rolled else "recorder crash", "who": "recorder",
                             "step": None,
                             "detected_after_s": (now - killed_at) if killed_at is not None else None,
                             "recovered_after_s": None,
                             "action": "new segment after the server's restart" if rolled else "restarted",
                             "segment": recovered})
        if not rolled:
            self.restarted[RECORDER] = self.restarted.get(RECORDER, 0) + 1
        self.recorder_open = (self.entries[-1], now)
        self.save()

    def recorder_ready(self) -> None:
        if self.recorder_open is not None:
            entry, t = self.recorder_open
            entry["recovered_after_s"] = time.time() - t
            self.recorder_open = None
            self.save()

    def progressed(self) -> None:
        """A step went by: a restarted server has recovered."""
        if self.server_open is not None:
            entry, t = self.server_open
            entry["recovered_after_s"] = time.time() - t
            self.server_open = None
            self.save()

    def poll(self) -> None:
        """Close the entries of restarted agents that reported again (their journal grew),
        and of lost agents the cloud server has removed from the team."""
        for agent, (entry, t, size) in list(self.open.items()):
            ckpt = self.dir.journal_of(agent)
            if ckpt.exists() and ckpt.stat().st_size > size:
                entry["recovered_after_s"] = time.time() - t
                del self.open[agent]
                self.save()
        if self.removal_open:
            removed = read_removed(self.out)
            for agent, (entry, t) in list(self.removal_open.items()):
                if agent in removed:
                    entry["recovered_after_s"] = time.time() - t
                    entry["removed_from_step"] = removed[agent]
                    del self.removal_open[agent]
                    self.save()


@dataclass(frozen=True, order=True)
class NemesisEvent:
    step: int
    action: str  # "kill" or "pause"
    target: int  # agent id
    seconds: float = 0.0


def parse_nemesis(spec: str, n: int, T: int) -> list[NemesisEvent]:
    """The events of a nemesis SPEC (see the module docstring), in step order."""
    seed, random_kills, events = 0, 0, []
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        name, _, arg = item.partition("=")
        try:
            if name == "seed":
                seed = int(arg)
            elif name == "kill-agents":
                random_kills = int(arg)
                if not 0 <= random_kills <= n:
                    raise ValueError(f"{random_kills} kills of {n} agents")
            elif name.partition("@")[0] in ("kill-server", "kill-recorder") and not arg:
                step = int(name.partition("@")[2])
                if not 0 <= step < T:
                    raise ConfigError("--nemesis", f"{item}: step {step} is not in 0..{T - 1}")
                target = SERVER if name.startswith("kill-server") else RECORDER
                events.append(NemesisEvent(step, "kill", target))
            elif name in ("kill-agent", "pause-agent"):
                who, _, when = arg.partition("@")
                step_s, _, secs = when.partition(":")
                i, step = int(who), int(step_s)
                if not 0 <= i < n:
                    raise ConfigError("--nemesis", f"{item}: agent {i} is not in 0..{n - 1}")
                if not 0 <= step < T:
                    raise ConfigError("--nemesis", f"{item}: step {step} is not in 0..{T - 1}")
                if name == "kill-agent":
                    events.append(NemesisEvent(step, "kill", i))
                else:
                    seconds = float(secs)
                    if not seconds > 0:
                        raise ValueError("the pause needs SECONDS > 0")
                    events.append(NemesisEvent(step, "pause", i, seconds))
            else:
                raise ConfigError("--nemesis", f"{item}: unknown item; expected seed=, kill-agents=, "
                                  "kill-agent=I@S, pause-agent=I@S:SECONDS, kill-server@S or kill-recorder@S")
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError("--nemesis", f"{item}: {exc}") from exc
    if random_kills:
        rng = np.random.default_rng(seed)
        agents = rng.choice(n, size=random_kills, replace=False)
        steps = rng.integers(1, max(T - 2, 2), size=random_kills)
        events += [NemesisEvent(int(s), "kill", int(a)) for a, s in zip(agents, steps, strict=True)]
    return sorted(events)


@dataclass
class Nemesis:
    """Applies the events as the run's steps go by; ``log`` lists what was done and when."""

    events: list[NemesisEvent]
    log: list[dict] = field(default_factory=list)
    resume_at: dict[int, float] = field(default_factory=dict)  # paused pid -> SIGCONT time
    killed_at: dict[int, float] = field(default_factory=dict)  # agent -> kill time

    def tick(self, step: int, pids: dict[str, int]) -> None:
        """Apply the events due at ``step``; ``pids``: agent id (or "server") -> pid."""
        now = time.monotonic()
        for pid, t in list(self.resume_at.items()):
            if now >= t:
                _signal(pid, signal.SIGCONT)
                del self.resume_at[pid]
        while self.events and self.events[0].step <= step:
            e = self.events.pop(0)
            pid = pids.get(TARGETS.get(e.target, str(e.target)))
            if pid is None:
                continue
            if e.action == "kill":
                _signal(pid, signal.SIGKILL)
                self.killed_at[e.target] = time.time()
            else:
                _signal(pid, signal.SIGSTOP)
                self.resume_at[pid] = now + e.seconds
            self.log.append({"step": step, "action": e.action, "agent": e.target, "pid": pid,
                             "seconds": e.seconds, "at": time.time()})

    def release(self) -> None:
        """SIGCONT every paused process (before stopping the run)."""
        for pid in list(self.resume_at):
            _signal(pid, signal.SIGCONT)
        self.resume_at.clear()




def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass
