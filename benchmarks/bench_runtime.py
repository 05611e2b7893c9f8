"""Print the distributed runtime's figures for example1-constrained in broadcast mode.

    .venv/bin/python benchmarks/bench_runtime.py [--n 100] [--steps 100] [--no-floor]

Reports launch time, steps per second, wall time from the command to the summary, CPU time per
agent step split into solve / messaging / overhead, the CPU per step of the cloud server, the
recorder and the supervisor (sampled from /proc while the run steps), and the ratio of the
measured step time to the floor set by all that CPU work spread over the machine's cores.
Baselines measured in the same run: the in-process simulator of the same scenario, and the
Zenoh fan-out/fan-in floor of n processes without control work (benchmarks/bench_zenoh_fanout.py),
once before and once after the run; the run's steps/s is reported as a fraction of their mean.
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

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_zenoh_fanout import fanout  # noqa: E402  (the floor, measured in the same run)


def sample_cpu(proc: subprocess.Popen, pids_file: Path) -> dict[str, float]:
    """CPU seconds (user + system) of the run's server, recorder and supervisor: the last value
    read from /proc/<pid>/stat every 50 ms until the run ends (a process's counters are gone
    once it has been reaped, so the last sample before its exit is what counts)."""
    tick = os.sysconf("SC_CLK_TCK")
    seen: dict[str, float] = {}
    while proc.poll() is None:
        try:
            pids = json.loads(pids_file.read_text())
        except (OSError, ValueError):
            pids = {}
        for role in ("server", "recorder", "supervisor"):
            pid = pids.get(role)
            if not isinstance(pid, int):
                continue
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            seen[role] = max(seen.get(role, 0.0), (int(fields[11]) + int(fields[12])) / tick)
        time.sleep(0.05)
    return seen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--extra", nargs="*", default=[], help="extra options for deepteams run")
    ap.add_argument("--global-solver", choices=("server", "agents"), default="server",
                    help="who solves the global problem (deepteams run --global-solver)")
    ap.add_argument("--no-floor", action="store_true", help="skip the fan-out floor runs")
    args = ap.parse_args()
    floors = [] if args.no_floor else [fanout(args.n, 200)]
    from deepteams.common.model.scenario import load
    from deepteams.common.simulate import simulate

    sc = load(args.scenario, overrides={"team.n": args.n, "team.T": args.steps})
    t = time.perf_counter()
    ref = simulate(sc)
    sim_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-m", "deepteams.agents.cli", "run", args.scenario, "--n", str(args.n),
             "--steps", str(args.steps), "--out", d, "--json", "--global-solver", args.global_solver,
             *args.extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        roles = sample_cpu(proc, Path(d) / "pids.json")
        stdout, stderr = proc.communicate()
        cmd_s = time.perf_counter() - t
        if proc.returncode != 0:
            raise SystemExit(f"deepteams run failed ({proc.returncode}): {stderr[-2000:]}")
    if not args.no_floor:
        floors.append(fanout(args.n, 200))
    s = json.loads(stdout)
    cpu = s["cpu_per_agent_step_us"]
    # The server's and recorder's CPU per step (the supervisor's is mostly after the run: it
    # reads the recording back for the summary, so it is printed but not counted per step).
    others_s = sum(v for k, v in roles.items() if k != "supervisor") / args.steps
    per_step_cpu_s = sum(cpu.values()) * 1e-6 * args.n + others_s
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
    # Whole-life CPU over the steps: the supervisor's is its forking and the summary, not the
    # stepping (sampled during the steps it is under 1 % of a core), so it is shown apart.
    print("  CPU per step of the other processes (their whole run / steps): " + ", ".join(
        f"{role} {cpu_s / args.steps * 1e3:.2f} ms" for role, cpu_s in sorted(roles.items())
        if role != "supervisor")
        + f"  (server and recorder: {others_s * 1e6 / args.n:.0f} us per agent step); supervisor "
          f"{roles.get('supervisor', 0.0):.2f} s in all (launch and summary, not per step)")
    print(f"  all CPU per agent step: {per_step_cpu_s * 1e6 / args.n:.0f} us")
    print(f"  measured step / CPU floor over {cores} cores: {step_s / floor_s:.2f}"
          f"  (floor {floor_s * 1e3:.1f} ms)")
    if floors:
        mean = sum(floors) / len(floors)
        print(f"  Zenoh fan-out floor (n={args.n}, no control work), before / after: "
              + " / ".join(f"{f:.1f}" for f in floors)
              + f" steps/s: the run reaches {s['steps_per_s'] / mean:.2f} of it")
    print(f"  messages {s['messages']}, bytes {s['bytes']}, cost {s['cost']:.10g} "
          f"(simulator {ref.cost:.10g}, |diff| {abs(s['cost'] - ref.cost):.2e})")


if __name__ == "__main__":
    main()
