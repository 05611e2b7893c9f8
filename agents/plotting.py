"""Paper-style figures (Figures 3 and 4): robot paths, center of mass, attacked robot, target."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from deepteams.common.runtime.results import Trajectory  # noqa: E402

__all__ = ["plot_swarm"]


def plot_swarm(traj: Trajectory, out: str | Path, *, shown: int = 30, title: str | None = None,
               seed: int = 0) -> Path:
    """Draw ``shown`` robot trajectories (the attacked ones always), x̄ and the target."""
    x, xbar, s = traj.x, traj.xbar, traj.s
    if x.shape[2] == 1:  # 1-D states drawn at (x, 0), as the recorder's scene draws them
        x, xbar, s = (np.concatenate([v, np.zeros_like(v)], axis=-1) for v in (x, xbar, s))
    n = x.shape[1]
    attacked = [int(i) for i in traj.attacked]
    others = [i for i in range(n) if i not in attacked]
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(others, size=min(shown - len(attacked), len(others)), replace=False)) \
        if others else []
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=120)
    for k, i in enumerate(pick):
        ax.plot(x[:, i, 0], x[:, i, 1], color="0.55", lw=0.8, alpha=0.8,
                label="robots" if k == 0 else None)
        ax.plot(x[0, i, 0], x[0, i, 1], "o", color="0.55", ms=2.5)
    for k, i in enumerate(attacked):
        ax.plot(x[:, i, 0], x[:, i, 1], "--", color="tab:red", lw=2.0,
                label="attacked robot" if k == 0 else None)
    ax.plot(xbar[:, 0], xbar[:, 1], ":", color="tab:blue", lw=2.4, label="center of mass")
    if np.isfinite(s).all():
        ax.plot(s[-1, 0], s[-1, 1], marker="*", color="gold", mec="k", ms=16, ls="none",
                label="target s")
    ax.set_xlabel("position $x^{(1)}$")
    ax.set_ylabel("position $x^{(2)}$")
    meta = traj.meta
    if title is None:
        title = f"{meta.get('scenario', '')}  n={n}, T={x.shape[0]}"
        if "method" in meta or "mode" in meta:
            title += f"  ({meta.get('mode', meta.get('method'))})"
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
