"""``deepteams study``: what knowing the deep state costs in messages and loses in performance.

For one scenario, runs a grid of consensus configurations (topology x weights x acceleration x
rounds per step) plus the broadcast and predicted baselines, and writes ``DIR/study.csv`` and PNG
plots of the trade-off. Grid points use the in-process twin of the distributed protocol
(:func:`simulate_informed` with :class:`ConsensusEstimator`), which the tests show equal to the
Zenoh protocol to 1e-12 in the estimates. Real Zenoh processes check the grid
(``source = zenoh`` rows, with their cost's distance to the twin's in ``zenoh_cost_diff``): the
first topology at every K of the grid, every other topology at the smallest K > 1 (or one K
for all with ``zenoh_rounds``).
"""

from __future__ import annotations

import csv
import json
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepteams.common.graphs import degrees
from deepteams.common.scenario import Scenario
from deepteams.common.simulate import simulate, simulate_informed
from deepteams.common.wire import Round, encode
from deepteams.consensus import analysis
from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

__all__ = ["StudyOptions", "run_study", "COLUMNS"]

COLUMNS = (
    "source", "topology", "weights", "accel", "rounds", "cost", "gap_pct", "deep_error",
    "deep_error_mean", "theory_error", "messages_per_agent_step", "received_per_agent_step",
    "bytes_per_agent_step", "wall_per_step_s", "max_violation", "slem", "zenoh_cost_diff",
    "zenoh_launch_s", "zenoh_stepping_s", "zenoh_wall_s", "zenoh_cpu_s",
)
# The last four: where a real run's time went (its launch to registered, its steps, the whole
# run with the interpreter's start, and the CPU seconds of all its processes).


@dataclass
class StudyOptions:
    scenario: Scenario
    scenario_arg: str
    out: Path
    topologies: tuple[str, ...] = ("ring", "grid", "star", "knn", "geometric")
    rounds: tuple[int, ...] = (1, 2, 5, 10, 20, 50)
    weights: tuple[str, ...] = ("metropolis",)
    accels: tuple[str | None, ...] = (None, "chebyshev")
    knn: int = 4
    radius: float | None = None
    p: float | None = None
    zenoh_rounds: int | None = None  # one K for every real-process check (default: see _zenoh_plan)
    zenoh: bool = True
    progress: bool = True
    overrides: tuple[str, ...] = ()


def _round_bytes(d_x: int) -> int:
    return len(encode(Round(10**4, 10**4, 10**6, time.time_ns(), round=10**3, z=(0.1,) * d_x)))


def _row(source, topo_name, weights, accel, K, res, ref_cost, topo, sc, wall_per_step,
         initial_spread) -> dict:
    deg = float(degrees(topo.adj).mean()) if topo is not None else 0.0
    err = res.extra.get("deep_error", np.zeros(sc.T))
    theory = (analysis.predicted_error(topo.W, K, accel) * initial_spread) if topo is not None \
        and K > 0 else ""
    return {
        "source": source, "topology": topo_name, "weights": weights, "accel": accel or "none",
        "rounds": K, "cost": res.cost, "gap_pct": 100.0 * (res.cost - ref_cost) / abs(ref_cost),
        "deep_error": float(np.max(err)), "deep_error_mean": float(np.mean(err)),
        "theory_error": theory, "messages_per_agent_step": K,
        "received_per_agent_step": K * deg, "bytes_per_agent_step": K * _round_bytes(sc.d_x),
        "wall_per_step_s": wall_per_step, "max_violation": res.max_violation,
        "slem": topo.rho if topo is not None else "", "zenoh_cost_diff": "",
        "zenoh_launch_s": "", "zenoh_stepping_s": "", "zenoh_wall_s": "", "zenoh_cpu_s": "",
    }


def _config(opts: StudyOptions, topo: str, weights: str, accel, K: int) -> ConsensusConfig:
    return ConsensusConfig(topology=topo, weights=weights, accel=accel, rounds=K, k=opts.knn,
                           radius=opts.radius, p=opts.p)


def _zenoh_point(opts: StudyOptions, topo: str, weights: str, accel, K: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "deepteams.agents.cli", "run", opts.scenario_arg,
               *opts.overrides, "--mode", "consensus", "--topology", topo, "--weights", weights,
               "--rounds", str(K), "--knn", str(opts.knn), "--round-timeout", "120", "--json",
               "--no-progress", "--no-record", "--out", d]
        if accel:
            cmd += ["--accel", accel]
        if opts.radius is not None:
            cmd += ["--radius", str(opts.radius)]
        if opts.p is not None:
            cmd += ["--p", str(opts.p)]
        t0, cpu0 = time.perf_counter(), _children_cpu()
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        if p.returncode != 0:
            raise RuntimeError(f"zenoh run of {topo} failed: {p.stderr[-500:]}")
        summary = json.loads(p.stdout)
        summary["study_wall_s"] = time.perf_counter() - t0
        summary["study_cpu_s"] = _children_cpu() - cpu0
        return summary


def _children_cpu() -> float:
    """CPU seconds (user + system) of every finished and reaped descendant of this process."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _zenoh_plan(opts: StudyOptions) -> list[tuple[str, int]]:
    """(topology, K) of the real-process rows: every K of the grid on the first topology, the
    smallest K > 1 on the others (``zenoh_rounds``: that K on every topology)."""
    if opts.zenoh_rounds:
        return [(t, opts.zenoh_rounds) for t in opts.topologies]
    small = min([k for k in opts.rounds if k > 1] or opts.rounds)
    first, *others = opts.topologies
    return [(first, K) for K in sorted(set(opts.rounds))] + [(t, small) for t in others]


def run_study(opts: StudyOptions) -> list[dict]:
    sc = opts.scenario
    opts.out.mkdir(parents=True, exist_ok=True)
    grid = [(t, w, a, K) for t in opts.topologies for w in opts.weights for a in opts.accels
            for K in opts.rounds]
    plan = _zenoh_plan(opts) if opts.zenoh else []
    total = len(grid) + 2 + len(plan)
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"study {sc.name}", unit="run", file=sys.stderr)
    t = time.perf_counter()
    ref = simulate(sc)
    ref_wall = (time.perf_counter() - t) / sc.T
    rows = [_row("in-process", "broadcast", "", None, 0, ref, ref.cost, None, sc, ref_wall, 0.0)]
    rows[0]["messages_per_agent_step"] = 1  # one state up; the broadcast down is one message
    rows[0]["received_per_agent_step"] = 1
    if bar:
        bar.update()
    pred = simulate_informed(sc, "predicted")
    rows.append(_row("in-process", "predicted", "", None, 0, pred, ref.cost, None, sc,
                     pred.wall_s / sc.T, 0.0))
    if bar:
        bar.update()
    xbar0 = sc.alpha @ sc.x0 / sc.n
    spread = float(np.max(np.linalg.norm(sc.alpha[:, None] * sc.x0 - xbar0, axis=1)))
    twins: dict[tuple, dict] = {}
    for topo_name, weights, accel, K in grid:
        topo = build_topology(_config(opts, topo_name, weights, accel, K), sc.n, sc.x0, sc.seed)
        res = simulate_informed(sc, ConsensusEstimator(topo, accel))
        row = _row("in-process", topo_name, weights, accel, K, res, ref.cost, topo, sc,
                   res.wall_s / sc.T, spread)
        rows.append(row)
        twins[(topo_name, weights, accel, K)] = row
        if bar:
            bar.update()
    if plan:
        for topo_name, K in plan:
            weights, accel = opts.weights[0], opts.accels[0]
            s = _zenoh_point(opts, topo_name, weights, accel, K)
            twin = twins.get((topo_name, weights, accel, K))
            if twin is None:
                topo = build_topology(_config(opts, topo_name, weights, accel, K), sc.n, sc.x0,
                                      sc.seed)
                twin = _row("in-process", topo_name, weights, accel, K,
                            simulate_informed(sc, ConsensusEstimator(topo, accel)), ref.cost, topo,
                            sc, 0.0, spread)
            row = dict(twin)
            row.update({
                "source": "zenoh", "cost": s["cost"],
                "gap_pct": 100.0 * (s["cost"] - ref.cost) / abs(ref.cost),
                "deep_error": s["deep_error"], "deep_error_mean": "",
                "messages_per_agent_step": s["messages"] / (sc.n * sc.T),
                "bytes_per_agent_step": s["bytes"] / (sc.n * sc.T),
                "wall_per_step_s": 1.0 / s["steps_per_s"] if s.get("steps_per_s") else "",
                "max_violation": s["max_violation"],
                "zenoh_cost_diff": abs(s["cost"] - twin["cost"]),
                "zenoh_launch_s": s.get("launch_s") or "",
                "zenoh_stepping_s": sc.T / s["steps_per_s"] if s.get("steps_per_s") else "",
                "zenoh_wall_s": s["study_wall_s"], "zenoh_cpu_s": s["study_cpu_s"],
            })
            rows.append(row)
            if bar:
                bar.update()
    if bar:
        bar.close()
    with open(opts.out / "study.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    _plots(rows, opts.out, sc.name)
    return rows


def _plots(rows: list[dict], out: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid_rows = [r for r in rows if r["source"] == "in-process" and r["rounds"] > 0]
    keys = sorted({(r["topology"], r["weights"], r["accel"]) for r in grid_rows})
    base = {r["topology"]: r for r in rows if r["topology"] in ("broadcast", "predicted")}
    zen = [r for r in rows if r["source"] == "zenoh"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), dpi=110)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    topo_names = sorted({k[0] for k in keys})
    for key in keys:
        pts = sorted((r for r in grid_rows if (r["topology"], r["weights"], r["accel"]) == key),
                     key=lambda r: r["rounds"])
        c = colors[topo_names.index(key[0]) % len(colors)]
        ls = "-" if key[2] == "none" else "--"
        label = f"{key[0]} ({key[1]}{', chebyshev' if key[2] != 'none' else ''})"
        xs = [r["received_per_agent_step"] for r in pts]
        axes[0].plot(xs, [max(abs(r["gap_pct"]), 1e-12) for r in pts], ls, marker="o", ms=3,
                     color=c, label=label)
        axes[1].plot(xs, [max(r["deep_error"], 1e-16) for r in pts], ls, marker="o", ms=3, color=c,
                     label=label)
        theory = [r["theory_error"] for r in pts if r["theory_error"] != ""]
        if key[2] == "none" and len(theory) == len(pts):
            axes[1].plot(xs, [max(t, 1e-16) for t in theory], ":", color=c, lw=1.2)
    for r in zen:
        axes[0].plot(r["received_per_agent_step"], max(abs(r["gap_pct"]), 1e-12), "kx", ms=8)
        axes[1].plot(r["received_per_agent_step"], max(r["deep_error"], 1e-16), "kx", ms=8)
    if "predicted" in base:
        axes[0].axhline(max(abs(base["predicted"]["gap_pct"]), 1e-12), color="0.4", lw=1,
                        ls="-.", label="predicted (no communication)")
    axes[0].set_xscale("log")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("messages received per agent per step")
    axes[0].set_ylabel("|team cost gap to broadcast| (%)")
    axes[0].set_title(f"{name}: cost of not knowing the deep state")
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("messages received per agent per step")
    axes[1].set_ylabel("max deep-state estimation error")
    axes[1].set_title("estimation error (dotted: spectral-gap bound; x: Zenoh run)")
    for ax in axes:
        ax.grid(True, which="both", lw=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out / "tradeoff.png")
    plt.close(fig)
