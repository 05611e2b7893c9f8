"""Batched groups at scale: ``deepteams run --agents-per-process K`` against ``deepteams solve``.

    .venv/bin/python benchmarks/bench_group.py [--cases 10000:500:20 100000:5000:10] [--pairs 2]

For each case n:K:T, alternated ``--pairs`` times in one period (this machine is noisy): the
in-process simulator (``deepteams solve``'s ``simulate``, one core) timed as T / its wall time,
then the distributed run with recording on (the server, the recorder and ceil(n / K) group
processes on all cores), its steps per second from its summary (T / the stepping phase).
Prints both, their ratio (issue 27's goals: >= 0.7 at n = 10^4, >= 1.0 at n = 10^5), the largest
|run - solve| of x and u, whether the recording is complete, ``deepteams analyze``'s history
violations and missing states, and the CPU per agent step of the groups and of the server.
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

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def solve_rate(n: int, T: int, scenario: str) -> tuple[float, object]:
    from deepteams.common.model.scenario import load
    from deepteams.common.simulate import simulate

    sc = load(scenario, overrides={"team.n": n, "team.T": T})
    t = time.perf_counter()
    ref = simulate(sc)
    return T / (time.perf_counter() - t), ref


def run_case(n: int, K: int, T: int, scenario: str, out: Path) -> dict:
    cmd = [sys.executable, "-m", "deepteams.agents.cli", "run", scenario, "--n", str(n), "--steps", str(T),
           "--agents-per-process", str(K), "--out", str(out), "--json", "--no-progress"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        return {"error": p.stderr[-500:]}
    summary = json.loads(p.stdout)
    a = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "analyze", str(out / "run.mcap"),
                        "--json"], capture_output=True, text=True, timeout=1800)
    analysis = json.loads(a.stdout) if a.returncode == 0 else {}
    return {"summary": summary, "analysis": analysis}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--cases", nargs="+", default=["10000:500:20", "100000:5000:10"])
    ap.add_argument("--pairs", type=int, default=2)
    args = ap.parse_args()
    for case in args.cases:
        n, K, T = (int(v) for v in case.split(":"))
        for pair in range(args.pairs):
            rate, ref = solve_rate(n, T, args.scenario)
            with tempfile.TemporaryDirectory() as tmp:
                got = run_case(n, K, T, args.scenario, Path(tmp) / "run")
                if "error" in got:
                    print(f"n={n} K={K} T={T} pair {pair}: run FAILED: {got['error']}")
                    continue
                s, an = got["summary"], got["analysis"]
                with np.load(Path(tmp) / "run" / "trajectory.npz") as z:
                    err = max(float(np.max(np.abs(z["x"] - ref.x))), float(np.max(np.abs(z["u"] - ref.u))))
            ratio = s["steps_per_s"] / rate
            rec = s.get("recording", {})
            cons = an.get("consistency", {})
            cpu = s["cpu_per_agent_step_us"]
            server = s.get("server", {})
            print(f"n={n} K={K} T={T} pair {pair}: solve {rate:.2f} steps/s, "
                  f"run {s['steps_per_s']:.2f} steps/s "
                  f"-> ratio {ratio:.2f}; max |run - solve| {err:.2g}; recording complete "
                  f"{rec.get('complete')} ({rec.get('written')} messages, missing {rec.get('missing')}); "
                  f"analyze: violations {cons.get('violations')}, states missing {an.get('states_missing')}; "
                  f"groups' CPU per agent step {sum(cpu.values()):.1f} us (solve {cpu['solve']:.1f}), "
                  f"server {server.get('cpu_per_agent_step_us') or float('nan'):.2f} us; "
                  f"launch {s.get('launch_s') or float('nan'):.1f} s, "
                  f"wall {s.get('wall_s') or float('nan'):.1f} s")


if __name__ == "__main__":
    main()
