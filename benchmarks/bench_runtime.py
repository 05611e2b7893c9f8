"""Print the distributed runtime's figures for example1-constrained in broadcast mode.

    .venv/bin/python benchmarks/bench_runtime.py [--n 100] [--steps 100]

Reports launch time, steps per second, wall time from the command to the summary, CPU time per
agent step split into solve / messaging / overhead, and the ratio of the measured step time to
the floor set by that CPU work spread over the machine's cores. The in-process simulator of the
same scenario is the baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--extra", nargs="*", default=[], help="extra options for deepteams run")
    ap.add_argument("--global-solver", choices=("server", "agents"), default="server",
                    help="who solves the global problem (deepteams run --global-solver)")
    args = ap.parse_args()
    from deepteams.common.scenario import load
    from deepteams.common.simulate import simulate

    sc = load(args.scenario, overrides={"team.n": args.n, "team.T": args.steps})
    t = time.perf_counter()
    ref = simulate(sc)
    sim_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        p = subprocess.run(
            [sys.executable, "-m", "deepteams.agents.cli", "run", args.scenario, "--n", str(args.n),
             "--steps", str(args.steps), "--out", d, "--json", "--global-solver", args.global_solver,
             *args.extra],
            capture_output=True, text=True, check=True,
        )
        cmd_s = time.perf_counter() - t
    s = json.loads(p.stdout)
    cpu = s["cpu_per_agent_step_us"]
    per_step_cpu_s = sum(cpu.values()) * 1e-6 * args.n
    cores = os.cpu_count() or 1
    floor_s = per_step_cpu_s / cores
    step_s = 1.0 / s["steps_per_s"]
    print(f"{args.scenario} broadcast, n={args.n}, T={args.steps}, {cores} cores, "
          f"global problem solved by the {args.global_solver}")
    print(f"  launch (first process -> all registered): {s['launch_s']:.2f} s (forking {s['fork_s']:.2f} s)")
    print(f"  steps per second: {s['steps_per_s']:.1f}   (step {step_s * 1e3:.1f} ms)")
    print(f"  wall, command to summary: {cmd_s:.2f} s   (in-process simulator: {sim_s:.2f} s,"
          f" ratio {cmd_s / sim_s:.1f}x)")
    print(f"  CPU per agent step: solve {cpu['solve']:.0f} us, messaging {cpu['messaging']:.0f} us,"
          f" overhead {cpu['overhead']:.0f} us")
    print(f"  measured step / CPU floor over {cores} cores: {step_s / floor_s:.2f}"
          f"  (floor {floor_s * 1e3:.1f} ms)")
    print(f"  messages {s['messages']}, bytes {s['bytes']}, cost {s['cost']:.10g} "
          f"(simulator {ref.cost:.10g}, |diff| {abs(s['cost'] - ref.cost):.2e})")


if __name__ == "__main__":
    main()
