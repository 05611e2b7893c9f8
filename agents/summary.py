"""The end of a supervised run: RUN_DIR/summary.json's measures and RUN_DIR/trajectory.npz.

Built from what the processes left in their journals (RUN_DIR/state: each agent's result, the
server's report and removals, a lost agent's journaled states) once they have all stopped; the
supervisor (agents/supervisor.py) adds what only it knows (faults, nemesis, recording, wall
time) and writes summary.json.

Permanent loss: the summary's cost, violation and deep state count the agents present at each
step (common/structures: team_phases), ``removed`` maps each lost agent to the step it left
from, ``phases`` lists every phase (first step, epoch, n), and the lost agent's trajectory is its
journaled states up to its last step in the team (NaN after).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepteams.agents.processes import RunOptions
from deepteams.broker.losses import read_removed
from deepteams.common.runtime.journal import read_journal
from deepteams.common.runtime.results import save_trajectory
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import report_of, results_of, resume_of
from deepteams.common.structures import TeamStructure
from deepteams.common.structures.core import present_mask, team_phases
from deepteams.version import __version__

__all__ = ["summarize", "hung_faults", "server_report"]


def server_report(out: Path) -> dict:
    """The cloud server's summary ({} if it wrote none; an old run directory's broker.json)."""
    return report_of(RunDir(out).server, legacy=Path(out) / "broker.json")


def _lost_trajectory(structure: TeamStructure, out: Path, run: str, i: int, until: int,
                     x: np.ndarray, u: np.ndarray) -> None:
    """Agent i's states and actions while it was in the team (steps < ``until``), from its
    journal; its last action counts 0 (no actuation) if it died before recording it."""
    from deepteams.common.wire import Keys

    path = RunDir(out).journal_of(i)
    view = read_journal(path, run)
    if view and path.name.startswith("agents-"):  # a batched group's: its rows of every batch
        from deepteams.agents.batch import group_resume

        a, _, b = path.stem.removeprefix("agents-").partition("-")
        g = group_resume(view, Keys(run), int(a), int(b), structure.shapes, structure.m)
        if g is not None:
            _, xs, us, _, _ = g
            for k, xk in xs.items():
                if k < until:
                    x[k, i] = xk[i - int(a)]
            for k, uk in us.items():
                if k < until:
                    u[k, i] = uk[i - int(a)]
            return
    r = resume_of(view, Keys(run), i, structure.shapes, structure.m) if view else None
    if r is None:
        return
    for k, xk in r.xs.items():
        if k < until:
            x[k, i] = xk
    for k, uk in r.us.items():
        if k < until:
            u[k, i] = uk


def hung_faults(out: Path) -> list[dict]:
    """The server's straggler events as faults: an agent that did not report in time."""
    events = server_report(out).get("events", [])
    return [{"kind": "agent late", "who": f"agent {e['agent']}", "step": e["step"],
             "detected_after_s": None, "recovered_after_s": None, "action": e["text"]}
            for e in events if e["kind"] == "straggled"]


def summarize(structure: TeamStructure, out: Path, run: str, opts: RunOptions, status: str,
              failure: str | None, t0: float, t_forked: float, endpoint: str) -> dict:
    """The run's summary from the processes' outputs in ``out``; writes trajectory.npz (its
    meta: this summary, without what the supervisor adds; ``xhat``: the deep state each agent
    acted on, if any)."""
    sc = structure.sc
    losses = read_removed(out)  # the cloud server's removals: agent -> the step it left from
    x = np.full((sc.T, sc.n, sc.d_x), np.nan)
    u = np.zeros((sc.T, sc.n, sc.d_u))
    messages = bytes_ = 0
    solve_ns = msg_ns = cpu_ns = 0
    agent_steps = 0
    max_slack = 0.0
    missing = []
    statuses: dict[str, int] = {}
    xhat = np.full((sc.T, sc.n, sc.d_x), np.nan)
    registered, finished, late = [], [], 0
    results = results_of(out, sc.n)  # each journal read once (a group's holds K results)
    for i in range(sc.n):
        res = results.get(i)
        if res is None:
            missing.append(i)
            if i in losses:
                _lost_trajectory(structure, out, run, i, losses[i], x, u)
            continue
        x[:, i], u[:, i] = res["x"], res["u"]
        if res["xhat"] is not None:
            xhat[:, i] = res["xhat"]
        meta = res["meta"]
        if meta.get("registered_at"):
            registered.append(meta["registered_at"])
        finished.append(meta.get("finished_at", 0.0))
        late += meta.get("late", 0)
        messages += meta["messages"]
        bytes_ += meta["bytes"]
        solve_ns += meta["solve_ns"]
        msg_ns += meta["msg_ns"]
        cpu_ns += meta["cpu_ns"]
        agent_steps += meta["steps"]
        max_slack = max(max_slack, meta["max_slack"])
        statuses[meta["status"]] = statuses.get(meta["status"], 0) + 1
    broker = server_report(out)
    if broker:
        messages += broker.get("messages", 0)
        bytes_ += broker.get("bytes", 0)
    present = present_mask(sc, losses)
    complete = set(missing) <= set(losses) and bool(np.isfinite(x[present]).all())
    xbar = structure.losses_deep_series(x, losses)
    stepping = broker.get("stepping_s")
    if opts.mode in ("consensus", "predicted") and finished:
        start = max(registered) if registered else broker.get("registered_at")
        stepping = (max(finished) - start) if start else None
        if registered:
            broker.setdefault("registered_at", max(registered))
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(xhat - xbar[:, None, :], axis=2)
    deep_error = float(np.nanmax(err)) if np.isfinite(err).any() else None
    summary = {
        "scenario": sc.name, "version": __version__, "run": run, "mode": opts.mode,
        "method": opts.method,
        "global_solver": broker.get("global_solver", "agents"),
        "status": status, "interrupted": status == "interrupted", "n": sc.n, "T": sc.T,
        "cost": structure.losses_cost(x, u, losses) if complete else None,
        "max_violation": structure.losses_violation(x, u, losses) if complete else None,
        "bounds_used": sc.rhc.bounds if sc.constrained else None,  # docs/split.md
        "max_slack": max_slack,
        "wall_s": None,
        "steps_per_s": (sc.T / stepping) if stepping else None,
        "launch_s": (broker["registered_at"] - t0) if "registered_at" in broker else None,
        "fork_s": t_forked - t0,
        "messages": messages, "bytes": bytes_,
        "stragglers": broker.get("stragglers", 0) + late, "dropped": broker.get("dropped", 0),
        "deep_error": deep_error,
        "agents_reporting": sc.n - len(missing), "agent_status": statuses,
        "cpu_per_agent_step_us": {
            "solve": solve_ns / 1e3 / max(agent_steps, 1),
            "messaging": msg_ns / 1e3 / max(agent_steps, 1),
            "overhead": (cpu_ns - solve_ns - msg_ns) / 1e3 / max(agent_steps, 1),
        },
        "endpoint": endpoint, "run_dir": str(out),
        # Permanent losses: the cost above counts the agents present at each step.
        "removed": {str(i): k for i, k in sorted(losses.items())},
        "phases": [{"step": p.start, "epoch": p.epoch, "n": len(p.present)}
                   for p in team_phases(sc, losses)],
    }
    if failure:
        summary["error"] = failure
    if "error" in broker:
        summary["error"] = broker["error"]
    try:
        save_trajectory(RunDir(out).trajectory, x, u, xbar, sc.s, sc.attacked_agents, summary,
                        present=present if losses else None, xhat=xhat if np.isfinite(xhat).any() else None)
    except OSError as exc:  # a full disk, the folder gone: the summary still says what happened
        summary["trajectory_error"] = f"{RunDir(out).trajectory}: {exc.strerror or exc}"
    if broker:
        summary["server"] = broker  # what broker.json held (the cloud server's own summary)
    return summary
