"""Batched groups at scale: ``deepteams run --agents-per-process K`` against ``deepteams solve``.

    .venv/bin/python benchmarks/bench_group.py [--cases 10000:500:20 100000:5000:10] [--pairs 2]
                                               [--before COMMIT]
    .venv/bin/python benchmarks/bench_group.py --law [--cases 10000:500:20] [--pairs 5]

For each case n:K:T, alternated ``--pairs`` times in one period (this machine is noisy): the
in-process simulator (``deepteams solve``'s ``simulate``, one core) timed as T / its wall time,
then the distributed run with recording on (the server, the recorder and ceil(n / K) group
processes on all cores), its steps per second from its summary (T / the stepping phase).
Prints both, their ratio (issue 27's goals: >= 0.7 at n = 10^4, >= 1.0 at n = 10^5), the largest
|run - solve| of x and u, whether the recording is complete, ``deepteams analyze``'s history
violations and missing states, and the CPU per agent step of the groups and of the server.
``--before COMMIT``: in each pair, after the run, the same run with that commit's package (on
PYTHONPATH), against the same ``solve`` timing.

``--law``: the groups' law alone, in this process (no Zenoh, one core; less sensitive to a
shared machine than the runs): the CPU time (thread time) of ceil(n / K) GroupLaws of K rows
stepping T steps on solve's trajectory, the server's global solution taken as the groups take
it, against one GroupLaw of all n rows (solve's LocalTeam arithmetic over all n rows at once),
alternated; per pair their ratio (the groups' cost per agent over the team's), and the groups'
law against solve's whole simulate. Every group's rows are checked against solve's actions,
bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_recorder_floor import package_of  # the package of a commit, for --before

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def solve_rate(n: int, T: int, scenario: str) -> tuple[float, object]:
    from deepteams.common.model.scenario import load
    from deepteams.common.simulate import simulate

    sc = load(scenario, overrides={"team.n": n, "team.T": T})
    t = time.perf_counter()
    ref = simulate(sc)
    return T / (time.perf_counter() - t), ref


def run_case(n: int, K: int, T: int, scenario: str, out: Path, code: Path | None = None) -> dict:
    """``deepteams run`` of this checkout, or with ``code`` of the package there (--before)."""
    cmd = [sys.executable, "-m", "deepteams.agents.cli", "run", scenario, "--n", str(n), "--steps", str(T),
           "--agents-per-process", str(K), "--out", str(out), "--json", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(code)} if code is not None else None
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=env)
    if p.returncode != 0:
        return {"error": p.stderr[-500:]}
    summary = json.loads(p.stdout)
    a = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "analyze", str(out / "run.mcap"),
                        "--json"], capture_output=True, text=True, timeout=1800)
    analysis = json.loads(a.stdout) if a.returncode == 0 else {}
    return {"summary": summary, "analysis": analysis}


def law_pairs(n: int, K: int, T: int, scenario: str, pairs: int) -> None:
    """``--law``: the groups' law against the team's, CPU time, alternated (module docstring)."""
    from deepteams.agents.batch import GroupLaw
    from deepteams.common.model.scenario import load
    from deepteams.common.simulate import simulate
    from deepteams.common.structures import structure_of

    sc = load(scenario, overrides={"team.n": n, "team.T": T})
    st = structure_of(sc)
    members = st.members()
    public = st.public_of_members(members)
    templates = st.templates("decomposed")
    ref = simulate(sc)
    server = st.global_solver(public, members[0], method="decomposed", n=n)
    solutions = [server.solution(k, ref.xbar[k][None, :]) for k in range(T)]

    def step_all(size: int) -> float:
        """CPU seconds of laws of ``size`` rows covering the team over T steps (made before)."""
        laws = [GroupLaw(st, public, members[a:a + size], method="decomposed", templates=templates, n=n)
                for a in range(0, n, size)]
        spent = 0.0
        for k in range(T):
            X = ref.xbar[k][None, :]
            t = time.thread_time()
            u = [law.act(k, ref.x[k, a:a + size], X, solutions[k])
                 for law, a in zip(laws, range(0, n, size), strict=True)]
            spent += time.thread_time() - t
            if not np.array_equal(np.concatenate(u), ref.u[k]):
                raise SystemExit(f"laws of {size} rows differ from solve at step {k}")
        return spent

    step_all(K)  # warm: templates, first-use allocations
    per_agent, whole = [], []
    for pair in range(pairs):
        t0 = time.thread_time()
        simulate(sc)
        t_solve = time.thread_time() - t0
        if pair % 2:  # either goes first in turn
            t_groups, t_team = step_all(K), step_all(n)
        else:
            t_team, t_groups = step_all(n), step_all(K)
        per_agent.append(t_groups / t_team)
        whole.append(t_groups / t_solve)
        print(f"n={n} K={K} T={T} law pair {pair}: {-(-n // K)} groups' law {t_groups * 1e3:.0f} ms CPU, "
              f"one law of {n} rows {t_team * 1e3:.0f} ms -> per agent {per_agent[-1]:.3f}; "
              f"solve's whole simulate {t_solve * 1e3:.0f} ms -> {whole[-1]:.3f}", flush=True)
    print(f"n={n} K={K} T={T} law: groups / team per agent median {np.median(per_agent):.3f} "
          f"(range {min(per_agent):.3f}-{max(per_agent):.3f}); groups / simulate median "
          f"{np.median(whole):.3f} (range {min(whole):.3f}-{max(whole):.3f}); load average "
          f"{os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--cases", nargs="+", default=["10000:500:20", "100000:5000:10"])
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--law", action="store_true", help="the groups' law alone, in this process")
    ap.add_argument("--before", default=None, metavar="COMMIT",
                    help="also run that commit of this checkout in each pair (solve, run, before), "
                         "for a ratio against the code before a change in the same period")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        before = package_of(args.before, Path(d) / "before") if args.before else None
        _main(args, before)


def _main(args, before: Path | None) -> None:
    if args.law:
        for case in args.cases:
            n, K, T = (int(v) for v in case.split(":"))
            law_pairs(n, K, T, args.scenario, args.pairs)
        return
    for case in args.cases:
        n, K, T = (int(v) for v in case.split(":"))
        for pair in range(args.pairs):
            rate, ref = solve_rate(n, T, args.scenario)
            for code in [None, *([before] if before is not None else [])]:
                _report(n, K, T, args.scenario, pair, rate, ref, code)


def _report(n: int, K: int, T: int, scenario: str, pair: int, rate: float, ref, code: Path | None) -> None:
    """One run against ``solve``'s ``rate`` and trajectory ``ref``: its figures, one line."""
    label = "run" if code is None else "before"
    with tempfile.TemporaryDirectory() as tmp:
        got = run_case(n, K, T, scenario, Path(tmp) / "run", code)
        if "error" in got:
            print(f"n={n} K={K} T={T} pair {pair}: {label} FAILED: {got['error']}")
            return
        s, an = got["summary"], got["analysis"]
        with np.load(Path(tmp) / "run" / "trajectory.npz") as z:
            err = max(float(np.max(np.abs(z["x"] - ref.x))), float(np.max(np.abs(z["u"] - ref.u))))
        ratio = s["steps_per_s"] / rate
        rec = s.get("recording", {})
        cons = an.get("consistency", {})
        cpu = s["cpu_per_agent_step_us"]
        server = s.get("server", {})
        print(f"n={n} K={K} T={T} pair {pair}: solve {rate:.2f} steps/s, "
              f"{label} {s['steps_per_s']:.2f} steps/s "
              f"-> ratio {ratio:.2f}; max |run - solve| {err:.2g}; recording complete "
              f"{rec.get('complete')} ({rec.get('written')} messages, missing {rec.get('missing')}); "
              f"analyze: violations {cons.get('violations')}, states missing {an.get('states_missing')}; "
              f"groups' CPU per agent step {sum(cpu.values()):.1f} us (solve {cpu['solve']:.1f}), "
              f"server {server.get('cpu_per_agent_step_us') or float('nan'):.2f} us; "
              f"launch {s.get('launch_s') or float('nan'):.1f} s, "
              f"wall {s.get('wall_s') or float('nan'):.1f} s")


if __name__ == "__main__":
    main()
