"""Where the time of ``deepteams study`` goes: the in-process grid, each real run's launch and steps.

    .venv/bin/python benchmarks/bench_study.py [SCENARIO] [study options...] [--out DIR]

Runs ``deepteams study`` as a subprocess (the arguments after the script are passed on; the
default is the default study) and prints from its study.csv: the in-process grid's wall time,
then per real-process row its launch (to registered), stepping, whole wall time (with the
launcher's fork and the summary) and CPU seconds of all its processes, and the whole study's
wall time. On a shared machine the CPU seconds are steadier than the wall times.
"""

from __future__ import annotations

import csv
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from deepteams.common.model.scenario import load


def _overrides(argv: list[str]) -> tuple[str, dict]:
    """The scenario and its --n/--steps overrides, as ``deepteams study`` reads them."""
    name = argv[0] if argv and not argv[0].startswith("-") else "example1-constrained"
    over = {}
    for flag, key in (("--n", "team.n"), ("--steps", "team.T")):
        if flag in argv:
            over[key] = int(argv[argv.index(flag) + 1])
    return name, over


def main(argv: list[str]) -> int:
    out = None
    if "--out" in argv:
        i = argv.index("--out")
        out = Path(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    with tempfile.TemporaryDirectory() as tmp:
        out = out or Path(tmp)
        name, over = _overrides(argv)
        T = load(name, overrides=over).T
        cmd = [sys.executable, "-m", "deepteams.agents.cli", "study", *argv, "--no-progress",
               "--out", str(out)]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        if p.returncode != 0:
            print(p.stderr[-2000:], file=sys.stderr)
            return p.returncode
        with open(out / "study.csv") as f:
            rows = list(csv.DictReader(f))
    grid = [r for r in rows if r["source"] == "in-process"]
    real = [r for r in rows if r["source"] == "zenoh"]
    grid_s = sum(float(r["wall_per_step_s"]) * T for r in grid)
    print(f"in-process: {len(grid)} runs, {grid_s:.1f} s (the grid's: CPU seconds, in the "
          f"background of the real runs)")
    print(f"{'topology':>10} {'K':>3} {'launch_s':>9} {'stepping_s':>10} {'wall_s':>7} "
          f"{'cpu_s':>7} {'cost_diff':>9}")
    for r in real:
        print(f"{r['topology']:>10} {r['rounds']:>3} {float(r['zenoh_launch_s']):9.1f} "
              f"{float(r['zenoh_stepping_s']):10.1f} {float(r['zenoh_wall_s']):7.1f} "
              f"{float(r['zenoh_cpu_s']):7.1f} {float(r['zenoh_cost_diff']):9.1e}")
    real_s = sum(float(r["zenoh_wall_s"]) for r in real)
    print(f"real runs: {len(real)}, {real_s:.1f} s (launch "
          f"{sum(float(r['zenoh_launch_s']) for r in real):.1f} s, stepping "
          f"{sum(float(r['zenoh_stepping_s']) for r in real):.1f} s, CPU "
          f"{sum(float(r['zenoh_cpu_s']) for r in real):.1f} s)")
    print(f"study: wall {wall:.1f} s, CPU {ru.ru_utime + ru.ru_stime:.1f} s (without the real "
          f"runs': they are not its children), outside the real runs {wall - real_s:.1f} s "
          f"(start, baselines, what is left of the grid, plots)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
