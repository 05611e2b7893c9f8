"""In-process simulator: microseconds per agent-step, vectorized (LocalTeam) vs the per-agent
loop, measured in the same run, and the fraction of QPs answered by the exact fast path.

    .venv/bin/python benchmarks/bench_inprocess.py [--scenario example1-constrained]
        [--n 1000 10000 100000] [--steps 5] [--loop-max 10000] [--rounds 1]

For each n: ``deepteams solve``'s simulator (common/structures/base.py, simulate_base) with
all local minimizers in one pass and piqp only for the agents where a bound binds, then the
per-agent loop (vectorized=False: one LocalRHC.local_action per agent, the agent processes' code) on
the same scenario. Both must give the same trajectories to the last bit (checked here too).
µs per agent-step = wall time / (n (T - 1)); rounds alternate the two paths and the median is
reported. The per-agent loop is skipped above ``--loop-max`` agents (it costs ~50 µs per
agent-step): the ratio is then against the loop's µs per agent-step at the largest n it ran,
which is flat in n. The early steps of example1-constrained are where the bounds bind (robots
far from the formation), so short runs (--steps 5) show the worst case; ``--steps 100`` (the
scenario's T) the whole run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from deepteams.common import rhc  # noqa: E402
from deepteams.common.model.scenario import load  # noqa: E402
from deepteams.common.structures.base import simulate_base  # noqa: E402


def _timed(sc, vectorized: bool):
    rhc.STATS.reset()
    t0 = time.perf_counter()
    res = simulate_base(sc, vectorized=vectorized)
    wall = time.perf_counter() - t0
    return res, wall, rhc.STATS.as_dict(), rhc.STATS.fraction("local"), rhc.STATS.fraction("global")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--loop-max", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    print(f"scenario {args.scenario}, T = {args.steps}, rounds {args.rounds}")
    print(f"{'n':>7} {'vectorized us':>14} {'per-agent us':>13} {'ratio':>7} "
          f"{'fast local':>10} {'fast global':>11} {'piqp solves':>11}")
    loop_us = None
    for n in args.n:
        sc = load(args.scenario, overrides={"team.n": n, "team.T": args.steps})
        steps = n * (sc.T - 1)
        vec_t, loop_t = [], []
        for _ in range(args.rounds):
            res, wall, stats, f_loc, f_glob = _timed(sc, True)
            vec_t.append(wall)
            if n <= args.loop_max:
                ref, wall_l, stats_l, _, _ = _timed(sc, False)
                loop_t.append(wall_l)
                assert np.array_equal(res.x, ref.x) and np.array_equal(res.u, ref.u), \
                    "vectorized and per-agent paths differ"
                assert stats == stats_l
        vec_us = 1e6 * statistics.median(vec_t) / steps
        measured = bool(loop_t)
        if measured:
            loop_us = 1e6 * statistics.median(loop_t) / steps
        ratio = loop_us / vec_us if loop_us else float("nan")
        loop_txt = f"{loop_us:13.1f}" if measured else f"{'(' + format(loop_us, '.1f') + ')':>13}"
        print(f"{n:7d} {vec_us:14.2f} {loop_txt} {ratio:6.1f}x {f_loc:10.3f} {f_glob:11.3f} "
              f"{stats['solver']['local'] + stats['solver']['global']:11d}", flush=True)
    print("ratio = per-agent loop / vectorized (µs per agent-step); in parentheses: the loop's figure "
          "at the largest n it ran (flat in n)")


if __name__ == "__main__":
    main()
