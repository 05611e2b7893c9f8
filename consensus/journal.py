"""The rounds a consensus peer sent, step by step: what a restarted peer repeats of its last step.

A peer's estimate at step k mixes its neighbours' rounds of step k, so a neighbour still in
step k - 1 when this peer was killed (it waited on its other side, or this peer's last round
died in Zenoh's send queue) needs this peer's rounds of step k - 1 again, and the restarted
process resumes at step k from its checkpoint with no memory of them: the two waited for each
other until the round timeout (seen with two adjacent peers killed a step apart). So every
peer appends ``[k, z_0, ..., z_{R-1}]`` (float64, z_r the iterate it sent in round r) to
``RUN_DIR/agents/<i>.rounds`` once step k's rounds are done, one ``write`` per step, and a
restarted peer reads the record of the step before the one it resumes at. A process killed
mid-write leaves at most a partial last record, which :meth:`RoundJournal.rounds_of` ignores.

>>> import tempfile, pathlib
>>> j = RoundJournal(pathlib.Path(tempfile.mkdtemp()) / "0.rounds", rounds=2, size=1)
>>> j.append(0, [(1.0,), (0.5,)]); j.append(1, [(2.0,), (1.5,)])
>>> j.rounds_of(0), j.rounds_of(1), j.rounds_of(2)
([(1.0,), (0.5,)], [(2.0,), (1.5,)], None)
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["RoundJournal"]


class RoundJournal:
    def __init__(self, path: Path, rounds: int, size: int, *, fresh: bool = False) -> None:
        """``fresh``: a first start, whose file (if any) is an earlier run's: removed."""
        self.path, self.rounds, self.size = Path(path), rounds, size
        if fresh:
            self.path.unlink(missing_ok=True)
        self.width = 1 + rounds * size
        self._fd: int | None = None
        self._rec = np.zeros(self.width)  # reused: no allocation per step

    def append(self, step: int, zs: Sequence[Sequence[float]]) -> None:
        """Step ``step``'s iterates, one per round (each of ``size`` numbers)."""
        if len(zs) != self.rounds or any(len(z) != self.size for z in zs):
            return  # not a complete step of this shape: nothing a restart could repeat
        if self._fd is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        rec = self._rec
        rec[0] = step
        rec[1:] = np.asarray(zs, dtype=np.float64).reshape(-1)
        os.write(self._fd, rec.data)

    def rounds_of(self, step: int) -> list[tuple[float, ...]] | None:
        """The iterates this peer sent in step ``step`` (the last record of it), or None."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        count = len(raw) // (8 * self.width)
        recs = np.frombuffer(raw[:count * 8 * self.width], dtype=np.float64).reshape(count, self.width)
        for rec in recs[::-1]:
            if rec[0] == step:
                z = rec[1:].reshape(self.rounds, self.size)
                return [tuple(row.tolist()) for row in z]
        return None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
