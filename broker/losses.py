"""Permanent loss (``deepteams run --on-loss continue``): what the supervisor and the server
say of it, in their journals (``RUN_DIR/state``, deepteams.common.runtime).

The supervisor lists the agents it will not restart again as the fact ``lost`` of its journal
(:func:`write_lost`); the cloud server polls it (:class:`LostWatch`) and removes such an agent
from the earliest step it has not broadcast yet, if the team can go on without it
(:func:`removal`). Its decisions are the fact ``removed`` of its own journal (agent -> step,
:func:`write_removed`), which a restarted server and the supervisor read back
(:func:`read_removed`), so a removal survives a server restart.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from deepteams.common.errors import ConfigError, RunError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.journal import Journal, read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.structures import TeamStructure
from deepteams.common.structures.core import team_phases

__all__ = ["write_lost", "read_lost", "read_removed", "write_removed", "LostWatch", "removal"]


def write_lost(journal: Journal, agents: set[int]) -> None:
    """Tell the cloud server that these agents are lost for good (the supervisor's journal)."""
    journal.fact("lost", json.dumps(sorted(agents)).encode())
    journal.flush()


def read_lost(out: Path | None) -> set[int]:
    if out is None:
        return set()
    got = read_journal(RunDir(out).supervisor).fact_json("lost", [])
    try:
        return {int(i) for i in got}
    except (ValueError, TypeError):
        return set()


def read_removed(out: Path | None) -> dict[int, int]:
    """The server's removals so far: agent -> the first step it is not in the team (a run
    directory of the layout before ``state/``: its ``removed.json``)."""
    if out is None:
        return {}
    got = read_journal(RunDir(out).server).fact_json("removed")
    if got is None and (Path(out) / "removed.json").exists():
        try:
            got = json.loads((Path(out) / "removed.json").read_text())
        except (OSError, ValueError):
            got = None
    try:
        return {int(i): int(k) for i, k in (got or {}).items()}
    except (ValueError, AttributeError, TypeError):
        return {}


def write_removed(journal: Journal, removed: dict[int, int]) -> None:
    """The server's removals so far, on disk before they take effect."""
    journal.fact("removed", json.dumps({str(i): s for i, s in removed.items()}).encode())
    journal.flush()


class LostWatch:
    """The supervisor's ``lost`` as the server polls it: read again only when the supervisor's
    journal changed (its mtime or size), since the server looks at it whenever it waits."""

    def __init__(self, out: Path | None) -> None:
        self.out = out
        self.seen: tuple[int, int] | None = None  # (mtime, size) of the journal read last

    def news(self, removed: Iterable[int]) -> set[int]:
        """Agents the supervisor declared lost that are not in ``removed`` (the server's) yet."""
        try:
            stat = RunDir(self.out).supervisor.stat() if self.out is not None else None
        except OSError:
            stat = None
        if stat is None:
            return set()
        seen = (stat.st_mtime_ns, stat.st_size)
        if seen == self.seen:
            return set()
        self.seen = seen
        return read_lost(self.out) - set(removed)


def removal(sc: Scenario, st: TeamStructure, removed: dict[int, int], present: tuple[int, ...],
            agents: set[int], k: int) -> dict[int, int]:
    """The removals of ``agents`` from step k on (the earliest step not broadcast), agent -> step
    in agent order; empty when none is in the team. RunError when the agents left cannot go on
    as a team, in this attack phase or one still to come."""
    agents = {i for i in agents if 0 <= i < sc.n and i not in removed}
    if not agents:
        return {}
    left = tuple(i for i in present if i not in agents)
    try:
        st.check_team(sc.phase_index(max(k, 0)), left)
        for ph in team_phases(sc, {**removed, **dict.fromkeys(agents, k)}):
            if ph.start >= k:  # the attack phases still to come, with the agents left
                st.check_team(ph.phase, ph.present)
    except ConfigError as exc:
        raise RunError(f"agent(s) {sorted(agents)} lost for good, and the team cannot go on "
                       f"without them: {exc}") from exc
    return dict.fromkeys(sorted(agents), max(k, 0))
