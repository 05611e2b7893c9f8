"""``deepteams study``: what knowing the deep state costs in messages and loses in performance.

For one scenario, runs a grid of consensus configurations (topology x weights x acceleration x
rounds per step) plus the broadcast and predicted baselines, and writes ``DIR/study.csv``, PNG
plots of the trade-off and ``DIR/study.json`` (the version, scenario and options that made
them). Grid points use the in-process twin of the distributed protocol
(:func:`simulate_informed` with :class:`ConsensusEstimator`), which the tests show equal to the
Zenoh protocol to 1e-12 in the estimates. Real Zenoh processes check the grid
(``source = zenoh`` rows, with their cost's distance to the twin's in ``zenoh_cost_diff``): the
first topology at every K of the grid, every other topology at the smallest K > 1 (or one K
for all with ``zenoh_rounds``). The grid runs in worker processes in the background of the real
runs, so its ``wall_per_step_s`` is each twin's CPU time per step (its wall time on a free core).
"""

from __future__ import annotations

import contextlib
import csv
import json
import multiprocessing
import os
import resource
import runpy
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepteams.common.errors import ConfigError, DeepTeamsError, GraphError
from deepteams.common.model.graphs import degrees
from deepteams.common.model.scenario import Scenario
from deepteams.common.simulate import simulate, simulate_informed
from deepteams.common.wire import Round, encode
from deepteams.consensus import analysis
from deepteams.consensus.protocol import ConsensusConfig, ConsensusEstimator, build_topology

__all__ = ["StudyOptions", "run_study", "COLUMNS"]

COLUMNS = (
    "source", "topology", "weights", "accel", "rounds", "cost", "gap_pct", "deep_error",
    "deep_error_mean", "theory_error", "messages_per_agent_step", "received_per_agent_step",
    "bytes_per_agent_step", "wall_per_step_s", "max_violation", "slem", "zenoh_cost_diff",
    "zenoh_launch_s", "zenoh_stepping_s", "zenoh_wall_s", "zenoh_cpu_s", "error",
)
# The last four: where a real run's time went (its launch to registered, its steps, the whole
# run with the interpreter's start, and the CPU seconds of all its processes). ``error``: why a
# configuration could not run (a disconnected graph at this n, a failed real run); its other
# cells are empty and the study goes on with the others.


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
    workers: int | None = None  # processes of the in-process grid (default: one per core)


ZENOH_TIMEOUT = 1800.0  # s, one real run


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
        "error": "",
    }


def _failed_row(source: str, topo_name: str, weights: str, accel, K: int, why: str) -> dict:
    """A configuration that could not run: its reason, every measure empty."""
    row = dict.fromkeys(COLUMNS, "")
    row.update(source=source, topology=topo_name, weights=weights, accel=accel or "none", rounds=K,
               error=why)
    return row


def _config(opts: StudyOptions, topo: str, weights: str, accel, K: int) -> ConsensusConfig:
    return ConsensusConfig(topology=topo, weights=weights, accel=accel, rounds=K, k=opts.knn,
                           radius=opts.radius, p=opts.p)


def _zenoh_argv(opts: StudyOptions, topo: str, weights: str, accel, K: int, out: str) -> list[str]:
    """The arguments of ``deepteams`` for one real-process row."""
    argv = ["run", opts.scenario_arg, *opts.overrides, "--mode", "consensus", "--topology", topo,
            "--weights", weights, "--rounds", str(K), "--knn", str(opts.knn), "--round-timeout",
            "120", "--json", "--no-progress", "--no-record", "--out", out]
    if accel:
        argv += ["--accel", accel]
    if opts.radius is not None:
        argv += ["--radius", str(opts.radius)]
    if opts.p is not None:
        argv += ["--p", str(opts.p)]
    return argv


# What ``deepteams run`` imports: loaded once in the launcher, not again by each real run.
PRELOAD = ["deepteams.agents.study", "deepteams.agents.cli", "deepteams.agents.commands",
           "deepteams.agents.supervisor", "deepteams.consensus.node"]


def _launcher():
    """A forkserver with ``deepteams run``'s modules loaded (started at its first use): each real
    run is a fork of it, a fresh process that does not start an interpreter and import again."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # as the deepteams command: many processes, few cores
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


def _cli(argv: list[str], d: str) -> None:
    """In a fork of the launcher: ``deepteams ARGV`` with its output in files of ``d``, then the
    CPU seconds of this process and all its (reaped) descendants in ``d/cpu``."""
    for fd, name in ((1, "stdout"), (2, "stderr")):
        f = os.open(Path(d, name), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    code = 1
    sys.argv = ["deepteams", *argv]
    try:
        # The command itself, as ``python -m deepteams.agents.cli ARGV`` would run it (the CLI
        # is the study's user, not a module it builds on: importing it here would be a cycle).
        runpy.run_module("deepteams.agents.cli", run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        usage = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
        Path(d, "cpu").write_text(str(sum(u.ru_utime + u.ru_stime for u in usage)))
    sys.exit(code)


def _zenoh_point(launcher, opts: StudyOptions, topo: str, weights: str, accel, K: int) -> dict:
    """The JSON summary of one real run, with its wall and CPU seconds (all its processes)."""
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        p = launcher.Process(target=_cli, args=(_zenoh_argv(opts, topo, weights, accel, K, d), d),
                             name=f"deepteams run {topo} K={K}")
        p.start()
        p.join(ZENOH_TIMEOUT)
        if p.exitcode is None:
            p.kill()  # its children die with it (PR_SET_PDEATHSIG)
            p.join()
        if p.exitcode != 0:
            raise RuntimeError(f"zenoh run of {topo} K={K} failed ({p.exitcode}): "
                               f"{Path(d, 'stderr').read_text()[-500:]}")
        summary = json.loads(Path(d, "stdout").read_text())
        summary["study_wall_s"] = time.perf_counter() - t0
        summary["study_cpu_s"] = float(Path(d, "cpu").read_text())
        return summary


def _zenoh_plan(opts: StudyOptions) -> list[tuple[str, int]]:
    """(topology, K) of the real-process rows: every K of the grid on the first topology, the
    smallest K > 1 on the others (``zenoh_rounds``: that K on every topology)."""
    if opts.zenoh_rounds:
        return [(t, opts.zenoh_rounds) for t in opts.topologies]
    small = min([k for k in opts.rounds if k > 1] or opts.rounds)
    first, *others = opts.topologies
    return [(first, K) for K in sorted(set(opts.rounds))] + [(t, small) for t in others]


_WORKER: dict = {}  # what every grid worker needs, set once in the worker


def _init_worker(opts: StudyOptions, ref_cost: float, spread: float, idle: bool) -> None:
    _WORKER.update(opts=opts, ref_cost=ref_cost, spread=spread)
    if idle:  # only the CPU the real runs leave idle: they are not slowed
        _set_idle(0, True)


def _set_idle(pid: int, idle: bool) -> None:
    """SCHED_IDLE (runs only on an idle core) or back to the normal policy, where available."""
    policy = os.SCHED_IDLE if idle else os.SCHED_OTHER
    with contextlib.suppress(AttributeError, OSError):  # not Linux, or not allowed: stays as is
        os.sched_setscheduler(pid, policy, os.sched_param(0))


def _grid_row(point: tuple[str, str, str | None, int]) -> dict:
    """One in-process twin; ``wall_per_step_s`` is its CPU time per step (its wall time on a
    free core), so that it stays a measure of the twin while real runs share the cores."""
    opts, sc = _WORKER["opts"], _WORKER["opts"].scenario
    topo_name, weights, accel, K = point
    try:
        topo = build_topology(_config(opts, topo_name, weights, accel, K), sc.n, sc.x0, sc.seed)
        cpu = time.process_time()
        res = simulate_informed(sc, ConsensusEstimator(topo, accel))
    except DeepTeamsError as exc:  # e.g. "graph is disconnected" at this n: the row says why
        return _failed_row("in-process", topo_name, weights, accel, K, str(exc))
    return _row("in-process", topo_name, weights, accel, K, res, _WORKER["ref_cost"], topo, sc,
                (time.process_time() - cpu) / sc.T, _WORKER["spread"])


def _workers(opts: StudyOptions) -> int:
    if opts.workers is not None:
        return max(1, opts.workers)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _check_topologies(opts: StudyOptions) -> None:
    """ConfigError naming the topologies when one lacks a parameter the study does not give
    (erdos-renyi without p; edges, which a study has no file for): every row of it failed.
    A graph that does not connect the team at this n stays a row that could not run."""
    from deepteams.agents.topology import topology_hint
    from deepteams.common.model import graphs

    sc = opts.scenario
    for topo in dict.fromkeys(opts.topologies):
        if topo == "edges":
            raise ConfigError("topologies", "topology 'edges' needs an edge list, which a study "
                                            "does not take: expected another topology")
        try:  # the graph alone (about 1 ms), not its weights' spectrum (13 s for a ring of 400)
            graphs.build(topo, sc.n, sc.x0, radius=opts.radius, k=opts.knn, p=opts.p, seed=sc.seed)
        except GraphError as exc:
            if "needs" in str(exc):
                raise ConfigError("topologies", topology_hint(str(exc))) from None


def run_study(opts: StudyOptions) -> list[dict]:
    """The baselines, the in-process grid and the real-process rows; writes study.csv and plots.

    The grid runs in worker processes (one per core) in the background of the real runs: they
    get only the CPU the real runs leave idle (their launches, their rounds' message waits), and
    a fair share once the real runs are done. Real runs go one at a time, each a fork of a
    launcher that has loaded ``deepteams run`` once."""
    sc = opts.scenario
    _check_topologies(opts)
    t_start = time.perf_counter()
    opts.out.mkdir(parents=True, exist_ok=True)
    grid = [(t, w, a, K) for t in opts.topologies for w in opts.weights for a in opts.accels
            for K in opts.rounds]
    plan = _zenoh_plan(opts) if opts.zenoh else []
    weights, accel = opts.weights[0], opts.accels[0]
    extra = sorted({(t, weights, accel, K) for t, K in plan} - set(grid))  # twins off the grid
    t = time.perf_counter()
    ref = simulate(sc)
    ref_wall = (time.perf_counter() - t) / sc.T
    rows = [_row("in-process", "broadcast", "", None, 0, ref, ref.cost, None, sc, ref_wall, 0.0)]
    rows[0]["messages_per_agent_step"] = 1  # one state up; the broadcast down is one message
    rows[0]["received_per_agent_step"] = 1
    xbar0 = sc.alpha @ sc.x0 / sc.n
    spread = float(np.max(np.linalg.norm(sc.alpha[:, None] * sc.x0 - xbar0, axis=1)))
    # Forked before any thread of this process starts (the progress bar's, the pool's).
    pool = multiprocessing.get_context("fork").Pool(
        _workers(opts), initializer=_init_worker, initargs=(opts, ref.cost, spread, bool(plan)))
    bar = None
    try:
        if opts.progress:
            from tqdm import tqdm

            bar = tqdm(total=len(grid) + 2 + len(plan), desc=f"study {sc.name}", unit="run",
                       file=sys.stderr)
            bar.update()

        def done(row: dict) -> None:
            if bar is not None:
                bar.update()
            if row.get("source") == "in-process":  # a grid row: on disk as soon as it is done
                partial.write(row)

        partial = _PartialCsv(opts.out / "study.csv")
        for row in rows:
            partial.write(row)

        pending = [pool.apply_async(_grid_row, (point,), callback=done) for point in grid]
        pending_extra = [pool.apply_async(_grid_row, (point,)) for point in extra]
        pool.close()
        pred = simulate_informed(sc, "predicted")
        rows.append(_row("in-process", "predicted", "", None, 0, pred, ref.cost, None, sc,
                         pred.wall_s / sc.T, 0.0))
        done(rows[-1])
        real = _real_runs(opts, plan, weights, accel, done)
        for worker in multiprocessing.active_children():  # on a shared machine idle CPU may
            _set_idle(worker.pid, False)  # never come: once the real runs are done, a fair share
        grid_rows = [r.get() for r in pending]
        twins = {point: row for point, row in zip(grid, grid_rows, strict=True)}
        twins.update(zip(extra, (r.get() for r in pending_extra), strict=True))
        pool.join()
    finally:
        pool.terminate()
        if bar is not None:
            bar.close()
        partial.close()
    rows += grid_rows
    for (topo_name, K), s in zip(plan, real, strict=True):
        twin = twins[(topo_name, weights, accel, K)]
        if "error" in s or twin["error"]:
            why = s.get("error") or twin["error"]
            rows.append(_failed_row("zenoh", topo_name, weights, accel, K, why))
            continue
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
    tmp = opts.out / "study.csv.tmp"  # the whole table in its order, over the rows as they came
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(opts.out / "study.csv")
    _plots([r for r in rows if not r["error"]], opts.out, sc.name)
    _describe(opts, len(rows), time.perf_counter() - t_start)
    return rows


class _PartialCsv:
    """study.csv while the study runs: each row appended (and flushed) as it finishes, so a
    study cut short keeps what it measured; the finished study rewrites it in order."""

    def __init__(self, path: Path) -> None:
        import threading

        self._lock = threading.Lock()  # the pool's result thread writes the grid's rows
        self._file = open(path, "w", newline="")  # noqa: SIM115 - closed in run_study's finally
        self._writer = csv.DictWriter(self._file, fieldnames=COLUMNS)
        self._writer.writeheader()
        self._file.flush()

    def write(self, row: dict) -> None:
        with self._lock:
            if not self._file.closed:
                self._writer.writerow(row)
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            self._file.close()


def _describe(opts: StudyOptions, rows: int, wall_s: float) -> None:
    """``study.json`` beside ``study.csv``: which code, scenario and options made it."""
    from deepteams.version import provenance

    sc = opts.scenario
    options = {k: v for k, v in vars(opts).items() if k not in ("scenario", "out", "progress")}
    options["accels"] = [a or "none" for a in opts.accels]
    (opts.out / "study.json").write_text(json.dumps({
        **provenance(), "scenario": {"name": sc.name, "arg": opts.scenario_arg, "n": sc.n,
                                     "T": sc.T, "seed": sc.seed},
        "options": options, "rows": rows, "wall_s": wall_s,
        "files": ["study.csv", "tradeoff.png"],
    }, indent=1, default=list))


def _real_runs(opts: StudyOptions, plan: list[tuple[str, int]], weights: str, accel,
               done) -> list[dict]:
    """The summaries of the real runs of ``plan``, in its order, one at a time (their rounds cost
    about 0.5 ms CPU per agent and round: two runs at once would share the same cores)."""
    launcher = _launcher() if plan else None
    out = []
    for topo, K in plan:
        try:
            out.append(_zenoh_point(launcher, opts, topo, weights, accel, K))
        except (RuntimeError, OSError, ValueError) as exc:  # one failed run: its row says why
            out.append({"error": str(exc)})
        done(out[-1])
    return out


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
