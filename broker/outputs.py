"""The outputs of ``deepteams broker --out DIR``: what ``deepteams run`` writes, from the server.

DIR/summary.json and DIR/trajectory.npz (x, u, xbar as ``deepteams run`` writes them), rebuilt
from what the server received: x_t from each step's State, u_t from the next State's ``u_prev``
(u_T = 0, as the cost has it), so a run launched by hand across machines has the outputs of
``deepteams run``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.files import replace_text
from deepteams.common.runtime.results import save_trajectory
from deepteams.common.structures import TeamStructure
from deepteams.common.structures.core import present_mask
from deepteams.common.wire import Report

__all__ = ["write_outputs"]


def write_outputs(out: Path, sc: Scenario, st: TeamStructure, served: dict, *, run: str, predicted: bool,
                  endpoint: str, secure: bool, x: np.ndarray, u: np.ndarray, removed: dict[int, int],
                  reports: dict[int, Report], max_slack: float, t_open: float) -> dict:
    """DIR/summary.json and DIR/trajectory.npz from the states (``x``, ``u``) and closing Reports
    the server received and its own summary ``served``; returns the summary written. Only the
    agents present at each step count (``removed``: the permanent losses)."""
    complete = bool(np.isfinite(x[present_mask(sc, removed)]).all())
    stepping = served.get("stepping_s")
    reported = list({id(r): r for r in reports.values()}.values())  # a batched group's Report: once
    summary = {
        "scenario": sc.name, "run": run, "mode": "predicted" if predicted else "broadcast",
        "status": served["status"], "interrupted": served["status"] == "interrupted",
        "n": sc.n, "T": sc.T,
        "cost": st.losses_cost(x, u, removed) if complete else None,
        "max_violation": st.losses_violation(x, u, removed) if complete else None,
        "max_slack": max_slack, "removed": {str(i): k for i, k in sorted(removed.items())},
        "wall_s": time.time() - t_open,
        "steps_per_s": (sc.T / stepping) if stepping else None,
        "launch_s": (served["registered_at"] - t_open) if "registered_at" in served else None,
        "messages": served.get("messages", 0) + sum(r.published for r in reported),
        "bytes": served.get("bytes", 0) + sum(r.bytes for r in reported),
        "stragglers": served.get("stragglers", 0), "dropped": served.get("dropped", 0),
        "agents_reporting": len(reports), "states_complete": complete,
        "endpoint": endpoint, "secure": secure,
        "run_dir": str(out), "source": "deepteams broker (what the server received)",
        "server": served,
    }
    if "error" in served:
        summary["error"] = served["error"]
    out = Path(out)
    save_trajectory(out / "trajectory.npz", x, u, st.losses_deep_series(x, removed), sc.s,
                    sc.attacked_agents, summary)
    replace_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary
