"""Grouped agents at scale: n agents in groups of K per process against deepteams solve.

    .venv/bin/python benchmarks/bench_group.py [--n 10000] [--per-process 500] [--steps 5]

Forks the cloud server and ceil(n / K) group processes (agents/group.py, broadcast mode), and
prints the wall time from the first fork to the last exit, beside the time of ``deepteams solve``
for the same scenario in this run (the baseline), and the largest |run - solve| of x and u; then
the stepping phase's time (the server's ``stepping_s``), its stragglers, and the CPU time of all
the run's processes (less noisy than wall time on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from deepteams.agents.group import run_grouped_team
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--per-process", type=int, default=500)
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    sc = load(args.scenario, overrides={"team.n": args.n, "team.T": args.steps})
    t = time.perf_counter()
    ref = simulate(sc)
    solve_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as out:
        res = run_grouped_team(sc, args.per_process, out)
        served = Path(out) / "broker.json"
        broker = json.loads(served.read_text()) if served.exists() else {}
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    err = max(float(np.nanmax(np.abs(res["x"] - ref.x))), float(np.nanmax(np.abs(res["u"] - ref.u))))
    ok = res["server_code"] == 0 and set(res["group_codes"]) == {0} and np.isfinite(res["x"]).all()
    print(f"n={args.n} K={args.per_process} T={args.steps}: grouped run {res['wall_s']:.1f} s "
          f"({len(res['group_codes'])} processes, {'ok' if ok else 'FAILED'}), solve {solve_s:.2f} s "
          f"(ratio {res['wall_s'] / solve_s:.0f}x); max |run - solve| = {err:.3g} (goal: <= 1e-9 "
          f"in <= 120 s)")
    print(f"  stepping {broker.get('stepping_s', float('nan')):.1f} s, stragglers "
          f"{broker.get('stragglers', '?')}, CPU of all processes {ru.ru_utime + ru.ru_stime:.1f} s")
    if not ok:
        print(f"  exit codes: server {res['server_code']}, groups {res['group_codes']}")


if __name__ == "__main__":
    main()
