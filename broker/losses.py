"""Permanent loss (``deepteams run --on-loss continue``): the run directory's loss files.

The supervisor lists the agents it will not restart again in RUN_DIR/lost.json
(:func:`write_lost`); the cloud server polls it (:class:`LostWatch`) and removes such an agent
from the earliest step it has not broadcast yet, if the team can go on without it
(:func:`removal`). Its decisions go to RUN_DIR/removed.json (agent -> step,
:func:`write_removed`), which a restarted server and the supervisor read back
(:func:`read_removed`), so a removal survives a server restart.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from deepteams.common.errors import ConfigError, RunError
from deepteams.common.files import replace_text
from deepteams.common.scenario import Scenario
from deepteams.common.structures import TeamStructure
from deepteams.common.structures.core import team_phases

__all__ = ["LOST_FILE", "REMOVED_FILE", "write_lost", "read_lost", "read_removed", "write_removed",
           "LostWatch", "removal"]

LOST_FILE = "lost.json"
"""RUN_DIR/lost.json: ``{"agents": [i, ...]}``, the agents lost for good (the supervisor's)."""

REMOVED_FILE = "removed.json"
"""RUN_DIR/removed.json: ``{"i": step}``, the step agent i left the team from (the server's)."""


def write_lost(out: Path, agents: set[int]) -> None:
    """Tell the cloud server that these agents are lost for good (atomic rewrite)."""
    replace_text(Path(out) / LOST_FILE, json.dumps({"agents": sorted(agents)}))


def read_lost(out: Path | None) -> set[int]:
    f = None if out is None else Path(out) / LOST_FILE
    if f is None or not f.exists():
        return set()
    try:
        return {int(i) for i in json.loads(f.read_text())["agents"]}
    except (OSError, ValueError, KeyError, TypeError):
        return set()


def read_removed(out: Path | None) -> dict[int, int]:
    """The server's removals so far: agent -> the first step it is not in the team."""
    f = None if out is None else Path(out) / REMOVED_FILE
    if f is None or not f.exists():
        return {}
    try:
        return {int(i): int(k) for i, k in json.loads(f.read_text()).items()}
    except (OSError, ValueError, AttributeError, TypeError):
        return {}


def write_removed(out: Path, removed: dict[int, int]) -> None:
    """The server's removals so far, on disk before they take effect (atomic rewrite)."""
    replace_text(Path(out) / REMOVED_FILE, json.dumps({str(i): s for i, s in removed.items()}))


class LostWatch:
    """RUN_DIR/lost.json as the server polls it: read again only when its mtime or size changed,
    since the server looks at it whenever it waits."""

    def __init__(self, out: Path | None) -> None:
        self.out = out
        self.seen: tuple[int, int] | None = None  # (mtime, size) of lost.json read last

    def news(self, removed: Iterable[int]) -> set[int]:
        """Agents the supervisor declared lost that are not in ``removed`` (the server's) yet."""
        f = None if self.out is None else Path(self.out) / LOST_FILE
        try:
            stat = f.stat() if f is not None else None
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
