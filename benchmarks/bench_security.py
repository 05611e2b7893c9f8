"""The cost of security: launch time and steps per second, secure versus plain, in one run.

    .venv/bin/python benchmarks/bench_security.py [--n 100] [--steps 100] [--repeats 2]

Runs ``deepteams run SCENARIO --json`` alternately plain (``tcp/``) and ``--secure`` (mutual
TLS on every link, the router's default-deny access control per role), ``--repeats`` times each,
on the same machine one after the other, and prints each run's figures, the medians and the
ratios secure / plain: launch (first process started until every agent registered; the
certificates are made beforehand, ``certs`` says how long that took), steps per second, wall
time from the command to the summary. It also checks that both kinds of run give the same cost.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _run(scenario: str, n: int, steps: int, out: Path, secure: bool, extra: list[str]) -> dict:
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "deepteams.agents.cli", "run", scenario, "--n", str(n),
         "--steps", str(steps), "--out", str(out), "--json", "--no-progress",
         *(["--secure"] if secure else []), *extra],
        capture_output=True, text=True,
    )
    if p.returncode != 0:
        raise SystemExit(f"deepteams run failed ({p.returncode}): {p.stderr[-2000:]}")
    s = json.loads(p.stdout)
    s["command_s"] = time.perf_counter() - t
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2, help="runs of each kind (default 2)")
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--extra", nargs="*", default=[], help="extra options for deepteams run")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats: expected at least 1")
    runs: dict[str, list[dict]] = {"plain": [], "secure": []}
    with tempfile.TemporaryDirectory() as d:
        for r in range(args.repeats):
            for kind in ("plain", "secure"):
                s = _run(args.scenario, args.n, args.steps, Path(d) / f"{kind}{r}",
                         kind == "secure", args.extra)
                runs[kind].append(s)
                certs = f", certificates made in {s['certs_s']:.2f} s" if "certs_s" in s else ""
                print(f"  {kind:6} #{r + 1}: launch {s['launch_s']:.2f} s, {s['steps_per_s']:.1f} "
                      f"steps/s, command {s['command_s']:.2f} s, cost {s['cost']:.10g}{certs}",
                      flush=True)
    costs = {s["cost"] for kind in runs.values() for s in kind}
    med = {kind: {key: statistics.median(s[key] for s in rs)
                  for key in ("launch_s", "steps_per_s", "command_s")} for kind, rs in runs.items()}
    cores = os.cpu_count() or 1
    print(f"{args.scenario}, n={args.n}, T={args.steps}, {cores} cores, medians of {args.repeats} "
          f"run(s) each, recording {'off' if '--no-record' in args.extra else 'on'}")
    for key, label in (("launch_s", "launch (s)"), ("steps_per_s", "steps per second"),
                       ("command_s", "command to summary (s)")):
        p, s = med["plain"][key], med["secure"][key]
        print(f"  {label:24} plain {p:8.2f}   secure {s:8.2f}   secure / plain {s / p:.2f}")
    print(f"  same cost in every run: {'yes' if len(costs) == 1 else 'NO: ' + str(sorted(costs))}")


if __name__ == "__main__":
    main()
