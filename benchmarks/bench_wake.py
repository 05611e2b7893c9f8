"""What sleeping between steps costs one agent: its CPU per step back to back and with pauses.

    .venv/bin/python benchmarks/bench_wake.py [--n 100] [--steps 300] [--gaps 0 0.001 0.005 0.02]

Records a broadcast run of example1-constrained (``deepteams run``), then replays its Params
and deep states into agent 5 of that run in this one process (its own Zenoh session, no router:
its puts go nowhere), sleeping ``gap`` seconds before each step, and prints the agent's thread
CPU per step (solve and messaging as the run's summary splits them) for each gap, and the ratio
to back to back. In a swarm an agent sleeps between its steps (about 30 ms at n = 100 on 2
cores); on a virtual machine whose idle cores the host gives to others, every step then starts
with cold caches. Figures only; nothing is asserted.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--agent", type=int, default=5)
    ap.add_argument("--gaps", type=float, nargs="+", default=[0.0, 0.001, 0.005, 0.02])
    args = ap.parse_args()

    import zenoh

    from deepteams.agents.agent import Agent, AgentOptions
    from deepteams.agents.serve import Done as _Done
    from deepteams.broker.replay import iter_raw
    from deepteams.common.model.scenario import load
    from deepteams.common.runtime.bus import make_config

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "run", "example1-constrained",
                        "--n", str(args.n), "--steps", str(args.steps), "--out", str(run_dir),
                        "--no-progress"], check=True, capture_output=True)
        summary = json.loads((run_dir / "summary.json").read_text())
        params, deeps = None, []
        for s in iter_raw(run_dir / "run.mcap"):
            if s.payload is None:
                continue
            if s.key.endswith("/cloud/params"):
                params = s.payload
            elif s.key.endswith("/cloud/deep"):
                deeps.append(s.payload)
        assert params is not None and deeps, "the recording has no Params or deep states"
        sc = load("example1-constrained", overrides={"team.n": args.n, "team.T": args.steps})
        print(f"agent {args.agent} of a recorded n={args.n} run, {len(deeps)} deep states replayed "
              f"in one process (the run itself: {summary['steps_per_s']:.1f} steps/s)")
        base = None
        with zenoh.open(make_config("peer")) as session:
            for gap in args.gaps:
                out = Path(tmp) / f"agent-{gap}"
                a = Agent(AgentOptions(sc, args.agent, summary["run"], [], out=out), session)
                a.register()
                a.handle("params", params)
                steps, t = 0, time.thread_time_ns()
                try:
                    for d in deeps:
                        if gap:
                            time.sleep(gap)
                        a.handle("deep", d)
                        steps += 1
                except _Done:
                    pass
                a.out.close()
                per = (time.thread_time_ns() - t) / max(steps, 1) / 1e3
                base = per if base is None else base
                print(f"  sleep {gap * 1e3:5.1f} ms before each step: {per:6.1f} us CPU per step "
                      f"(solve {a.solve_ns / steps / 1e3:.1f}, messaging {a.msg_ns / steps / 1e3:.1f}),"
                      f" {per / base:.1f}x back to back")


if __name__ == "__main__":
    main()
