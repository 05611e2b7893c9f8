"""Print what recording costs: steps per second with and without a recorder, file size, and
messages written versus published.

    .venv/bin/python benchmarks/bench_recorder.py [--n 100] [--steps 50] [--repeat 1]

Runs ``deepteams run SCENARIO --period 0`` (lockstep, as fast as possible) twice per repeat: alone,
and with ``deepteams record`` attached. The recorder is started first and waits for the run's
router (``--wait``), as the supervisor will start it before the agents. Steps per second are the
cloud server's (the stepping phase only, launch excluded). Figures only; nothing is asserted.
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

from deepteams.common.runtime.views import recording_report

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

CLI = [sys.executable, "-m", "deepteams.agents.cli"]
LOGCLI = [sys.executable, "-m", "deepteams.broker.logcli"]


def run(args: argparse.Namespace, out: Path, record: bool) -> dict:
    p = subprocess.run(
        [*CLI, "run", args.scenario, "--n", str(args.n), "--steps", str(args.steps), "--period", "0",
         "--out", str(out), "--json", "--no-progress", *([] if record else ["--no-record"])],
        capture_output=True, text=True, timeout=1800,
    )
    if p.returncode != 0:
        raise SystemExit(f"deepteams run failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout)


def recorded_run(args: argparse.Namespace, out: Path) -> tuple[dict, dict, Path]:
    """``deepteams run`` with its own recorder (the default): summary, recorder report, file."""
    summary = run(args, out, record=True)
    return summary, recording_report(out), out / "run.mcap"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100, help="agents (default 100)")
    ap.add_argument("--steps", type=int, default=50, help="horizon T (default 50)")
    ap.add_argument("--scenario", default="example1-constrained",
                    help="scenario (default example1-constrained)")
    ap.add_argument("--repeat", type=int, default=1, help="pairs of runs, alternating (default 1)")
    args = ap.parse_args()
    plain, recorded = [], []
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.repeat):
            a = Path(d) / f"plain{k}"
            plain.append(run(args, a, record=False))
            b = Path(d) / f"rec{k}"
            summary, report, mcap = recorded_run(args, b)
            recorded.append((summary, report, mcap.stat().st_size))
        t0 = time.perf_counter()
        from deepteams.broker.analysis import analyze

        res = analyze(mcap)
        analyze_s = time.perf_counter() - t0
    sps_plain = [s["steps_per_s"] for s in plain]
    sps_rec = [s["steps_per_s"] for s, _, _ in recorded]
    summary, report, size = recorded[-1]
    t = report["totals"]
    agent_steps = args.n * args.steps
    mean_plain, mean_rec = sum(sps_plain) / len(sps_plain), sum(sps_rec) / len(sps_rec)
    print(f"{args.scenario} broadcast, n={args.n}, T={args.steps}, --period 0, {os.cpu_count()} cores, "
          f"{args.repeat} pair(s) of runs")
    print(f"  steps per second without recorder: {', '.join(f'{v:.1f}' for v in sps_plain)}")
    print(f"  steps per second with recorder:    {', '.join(f'{v:.1f}' for v in sps_rec)}")
    print(f"  recorder overhead on steps/s: {100 * (1 - mean_rec / mean_plain):+.1f} %")
    print(f"  file: {size / 1e6:.2f} MB, {size / agent_steps:.0f} bytes per agent-step, "
          f"{t['mcap_messages']} MCAP messages ({t['derived']} derived)")
    wire_bytes = t["bytes"]
    print(f"  wire payloads: {wire_bytes / agent_steps:.0f} bytes per agent-step; file / wire = "
          f"{size / wire_bytes:.2f}")
    short = [k for k, c in report["channels"].items() if c["missing"]]
    print(f"  messages written {t['written']} vs published {t['published']} (missing {t['missing']}, "
          f"malformed {t['malformed']}, {len(short)} channels short; run's own count {summary['messages']})")
    if report["senders_unreported"]:
        print(f"  senders whose Report never arrived: {report['senders_unreported']} "
              f"({t['unreported']} messages written on their keys)")
    print(f"  recorder drain after the stop signal: {report['drain']} in {report['drain_s']:.2f} s")
    print(f"  analyze(FILE): {analyze_s:.2f} s; cost {res['cost']!r} vs summary {summary['cost']!r} "
          f"({'equal' if res['cost'] == summary['cost'] else 'DIFFERENT'})")


if __name__ == "__main__":
    main()
