"""Per-step checkpoints of one agent: what a restarted agent process resumes from.

Agent i appends one record per step to ``RUN_DIR/agents/<i>.ckpt`` right after it published its
state x_k: ``[k, slack, x_k (d_x), u_{k-1} (d_u), X_{k-1} (m d_x)]`` as float64, X being the
aggregate the agent acted on (u and X of step -1 are zeros). One ``write`` of a few dozen bytes
per step (a few microseconds); a process killed mid-write leaves at most a partial last record,
which :meth:`Checkpoint.read` ignores.
An agent's action depends only on (step, state, aggregate, phase) and its noise stream is
seeded per agent and step, so resuming from the last record reproduces the fault-free run.

>>> import tempfile, pathlib
>>> ck = Checkpoint(pathlib.Path(tempfile.mkdtemp()) / "0.ckpt", d_x=2, d_u=1, m=1)
>>> ck.append(0, 0.0, np.array([1.0, 2.0]), np.zeros(1), np.zeros((1, 2)))
>>> ck.append(1, 0.5, np.array([1.5, 2.5]), np.array([0.5]), np.array([[1.0, 1.0]]))
>>> r = ck.read(); (r.step, r.x.tolist(), r.slack)
(1, [1.5, 2.5], 0.5)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Checkpoint", "Resume"]


@dataclass(frozen=True)
class Resume:
    """What a restarted agent knows of itself: the last step it reported and its history."""

    step: int
    slack: float
    x: np.ndarray  # x_step (d_x,)
    u_prev: np.ndarray  # u_{step-1} (d_u,)
    xs: dict[int, np.ndarray]  # every recorded x_k
    us: dict[int, np.ndarray]  # every recorded u_k (k < step)
    Xs: dict[int, np.ndarray]  # every recorded aggregate X_k (m, d_x) the agent acted on (k < step)


class Checkpoint:
    def __init__(self, path: Path, d_x: int, d_u: int, m: int) -> None:
        self.path, self.d_x, self.d_u, self.m = Path(path), d_x, d_u, m
        self.width = 2 + d_x + d_u + m * d_x
        self._fd: int | None = None
        self._rec = np.zeros(self.width)  # the record being written (reused: no allocation per step)

    def append(self, k: int, slack: float, x: np.ndarray, u_prev: np.ndarray, X_prev: np.ndarray) -> None:
        if self._fd is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        rec, d_x, d_u = self._rec, self.d_x, self.d_u
        rec[0], rec[1] = k, slack
        rec[2:2 + d_x] = x
        rec[2 + d_x:2 + d_x + d_u] = u_prev
        X = rec[2 + d_x + d_u:]
        X[:] = np.asarray(X_prev, dtype=np.float64).reshape(-1)
        if not np.isfinite(X).all():
            X[:] = np.nan_to_num(X)
        os.write(self._fd, rec.data)  # one record, written from the buffer (no copy)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def remove(self) -> None:
        self.close()
        self.path.unlink(missing_ok=True)

    def read(self) -> Resume | None:
        """The last complete record and the history before it; None without any record."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        count = len(raw) // (8 * self.width)
        if count == 0:
            return None
        recs = np.frombuffer(raw[:count * 8 * self.width], dtype=np.float64).reshape(count, self.width)
        d_x, d_u = self.d_x, self.d_u
        xs, us, Xs = {}, {}, {}
        for rec in recs:  # a step recorded twice (after a restart) keeps its last record
            k = int(rec[0])
            xs[k] = rec[2:2 + d_x].copy()
            if k > 0:
                us[k - 1] = rec[2 + d_x:2 + d_x + d_u].copy()
                Xs[k - 1] = rec[2 + d_x + d_u:].reshape(self.m, d_x).copy()
        last = recs[-1]
        k = int(last[0])
        return Resume(step=k, slack=float(last[1]), x=xs[k], u_prev=us.get(k - 1, np.zeros(d_u)),
                      xs=xs, us=us, Xs=Xs)
