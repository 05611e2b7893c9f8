"""Consensus rounds per second against the bare-ring floor, and the launch time, in one run.

    .venv/bin/python benchmarks/bench_consensus.py [--n 100] [--rounds 20] [--steps 40] [--repeat 2]
        [--record] [--floor-rounds 1000]

Alternates benchmarks/bench_ring_floor.py's bare Zenoh ring of n peer processes (one small value
per round with both neighbours) with ``deepteams run example1-constrained --mode consensus
--topology ring --rounds K`` over the same n, and prints each run's launch time (first process
started until every agent registered), its rounds per second (steps/s x K: the control work of
a step counts against its rounds) and the ratio to the floor measured just before and just
after it (their mean: on a shared machine the floor alone moved 2x within minutes); also the
CPU time per round of a floor peer against a consensus peer's (all threads; on a machine whose
cores are all busy the rounds/s ratio follows it, and it is less noisy when others share it).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ring_floor import ring_stats  # noqa: E402


def consensus(n: int, K: int, steps: int, record: bool) -> dict:
    exe = Path(sys.executable).with_name("deepteams")
    with tempfile.TemporaryDirectory() as out:
        cmd = [str(exe), "run", "example1-constrained", "--n", str(n), "--steps", str(steps),
               "--mode", "consensus", "--topology", "ring", "--rounds", str(K), "--json", "--out", out]
        if not record:
            cmd.append("--no-record")
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if res.returncode != 0:
            raise RuntimeError(res.stderr[-2000:])
        return json.loads(res.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--record", action="store_true", help="keep the recorder on (default off)")
    ap.add_argument("--floor-rounds", type=int, default=1000,
                    help="rounds of each floor run: about the consensus run's (400 rounds read "
                         "15-25 %% lower than 2000: the ring's start is slower)")
    args = ap.parse_args()
    ratios, cpu_ratios = [], []
    for rep in range(args.repeat):
        before = ring_stats(args.n, args.floor_rounds)
        s = consensus(args.n, args.rounds, args.steps, args.record)
        after = ring_stats(args.n, args.floor_rounds)
        floor = (before["rounds_per_s"] + after["rounds_per_s"]) / 2
        floor_cpu = (before["cpu_us_per_round"] + after["cpu_us_per_round"]) / 2
        rps = s["steps_per_s"] * args.rounds
        ratios.append(rps / floor)
        cpu = s["cpu_per_agent_step_us"]
        per_round = sum(cpu.values()) / args.rounds
        cpu_ratios.append(floor_cpu / per_round)
        print(f"[{rep}] ring floor {before['rounds_per_s']:.1f} / {after['rounds_per_s']:.1f} rounds/s "
              f"(before / after), {floor_cpu:.0f} us CPU per round "
              f"and process; consensus n={args.n} K={args.rounds}: launch {s['launch_s']:.2f} s, "
              f"{s['steps_per_s']:.2f} steps/s = {rps:.1f} rounds/s, ratio {rps / floor:.2f}; CPU per "
              f"agent-step us: solve {cpu['solve']:.0f}, messaging {cpu['messaging']:.0f}, overhead "
              f"{cpu['overhead']:.0f} (all threads, launch included: {per_round:.0f} per round)", flush=True)
    print(f"ratio to the ring floor: min {min(ratios):.2f}, max {max(ratios):.2f} (goal >= 0.7); "
          f"floor CPU per round / consensus CPU per round: min {min(cpu_ratios):.2f}, "
          f"max {max(cpu_ratios):.2f}")


if __name__ == "__main__":
    main()
