"""Trajectory files (.npz) shared by ``solve --out``, ``run --out`` and ``plot``.

Keys: ``x`` (T, n, d_x), ``u`` (T, n, d_u), ``xbar`` (T, d_x), ``s`` (T, d_x), ``attacked``
(indices), ``meta`` (a JSON string with the summary); after a permanent loss (``deepteams run
--on-loss continue``) also ``present`` (T, n) bool: agent i is in the team at step t (a lost
agent's states are NaN from the step it left from).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepteams.common.errors import ConfigError

__all__ = ["Result", "Trajectory", "save_trajectory", "load_trajectory"]


@dataclass
class Result:
    """A run's trajectories and figures. x (T, n, d_x), u (T, n, d_u), xbar (T, d_x)."""

    method: str
    x: np.ndarray
    u: np.ndarray
    xbar: np.ndarray
    cost: float
    max_violation: float
    wall_s: float
    max_slack: float = 0.0
    extra: dict = field(default_factory=dict)

    def summary(self, sc) -> dict:
        return {
            "scenario": sc.name, "cost": self.cost, "max_violation": self.max_violation,
            "n": sc.n, "T": sc.T, "method": self.method, "wall_s": self.wall_s,
            "constrained": sc.constrained, "max_slack": self.max_slack, **self.extra,
        }


@dataclass(frozen=True)
class Trajectory:
    x: np.ndarray
    u: np.ndarray
    xbar: np.ndarray
    s: np.ndarray
    attacked: np.ndarray
    meta: dict


def save_trajectory(path: str | Path, x, u, xbar, s, attacked, meta: dict,
                    present: np.ndarray | None = None, xhat: np.ndarray | None = None) -> Path:
    """``xhat`` (T, n, d_x): the deep state each agent acted on (consensus, predicted). Returns
    the path written: ``path``, with ``.npz`` added when it has another suffix (as numpy does)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"x": x, "u": u, "xbar": xbar, "s": s, "attacked": np.asarray(attacked, dtype=int),
              "meta": np.array(json.dumps(meta))}
    if present is not None:
        arrays["present"] = np.asarray(present, dtype=bool)
    if xhat is not None:
        arrays["xhat"] = np.asarray(xhat, dtype=float)
    np.savez(path, **arrays)
    return path


def load_trajectory(path: str | Path) -> Trajectory:
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = {"x", "u", "xbar"} - set(f.files)
            if missing:
                raise ConfigError(str(path), f"not a trajectory file: missing {sorted(missing)}")
            x, u, xbar = f["x"], f["u"], f["xbar"]
            s = f["s"] if "s" in f.files else np.full_like(xbar, np.nan)
            attacked = f["attacked"] if "attacked" in f.files else np.zeros(0, dtype=int)
            meta = json.loads(str(f["meta"])) if "meta" in f.files else {}
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:
        raise ConfigError(str(path), f"cannot read trajectory file: {exc}") from exc
    # The shapes the readers index (plot, analyze): x (T, n, d_x), u (T, n, d_u), xbar (T, d_x).
    if x.ndim != 3 or 0 in x.shape:
        raise ConfigError(f"{path}: x", f"expected states of shape (T, n, d_x), found {x.shape}")
    T, _, d = x.shape
    if u.ndim != 3 or u.shape[:2] != x.shape[:2]:
        raise ConfigError(f"{path}: u", f"expected actions of shape ({T}, {x.shape[1]}, d_u), "
                                        f"found {u.shape}")
    if xbar.shape != (T, d):
        raise ConfigError(f"{path}: xbar", f"expected deep states of shape ({T}, {d}), found {xbar.shape}")
    if s.shape != (T, d):
        s = np.full_like(xbar, np.nan)  # no usable target: not drawn
    return Trajectory(x=x, u=u, xbar=xbar, s=s, attacked=attacked, meta=meta)
