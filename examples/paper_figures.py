"""The paper's figures through the Python API: Figures 3 and 4 (Example 1 unconstrained and
constrained, robot 0 attacked and protected), each from a distributed run (one OS process per
agent over Zenoh) checked against the in-process solution, and the communication-versus-
consensus figure (``deepteams.study``).

    python examples/paper_figures.py                    # the paper's n = 100, T = 100 (minutes)
    python examples/paper_figures.py --n 10 --steps 20  # a quick look (seconds)

Writes OUT/fig3.png, OUT/fig4.png, OUT/study/tradeoff.png (and the runs' directories), and prints
each figure's team cost.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import deepteams

FIGURES = {"fig3": "example1-attacked", "fig4": "example1-constrained-attacked"}


def main(n: int, steps: int, out: Path, topologies: list[str], rounds: list[int],
         zenoh: bool) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    costs = {}
    for fig, name in FIGURES.items():
        sc = deepteams.load(name, n=n, steps=steps)
        ref = deepteams.solve(sc)
        summary = deepteams.run(sc, out=out / f"run-{fig}")
        if summary.status != "finished" or abs(summary.cost - ref.cost) > 1e-9 * max(1.0, abs(ref.cost)):
            raise SystemExit(f"{fig}: the run ({summary.status}, cost {summary.cost}) is not the "
                             f"in-process solution (cost {ref.cost})")
        path = deepteams.plot(deepteams.read_run(summary.run_dir), out / f"{fig}.png",
                              title=f"{name}: n={n}, T={steps}, cost {summary.cost:.4f}")
        costs[fig] = summary.cost
        print(f"{path}: {name}, cost {summary.cost:.10g} (in process {ref.cost:.10g}), "
              f"max violation {summary.max_violation:.3g}")
    rows = deepteams.study("example1-constrained", n=n, steps=steps, topologies=tuple(topologies),
                           rounds=tuple(rounds), out=out / "study", zenoh=zenoh,
                           zenoh_rounds=min(r for r in rounds if r > 1) if zenoh else None)
    print(f"{out / 'study' / 'tradeoff.png'}: {len(rows)} configurations")
    return costs


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="agents (default 100, the paper's)")
    ap.add_argument("--steps", type=int, default=100, help="horizon T (default 100, the paper's)")
    ap.add_argument("--out", type=Path, default=Path("figures"), help="output folder (default figures)")
    ap.add_argument("--topologies", nargs="+", default=["ring", "grid", "star", "knn", "geometric"],
                    help="the study's topologies")
    ap.add_argument("--rounds", nargs="+", type=int, default=[1, 2, 5, 10, 20, 50],
                    help="the study's consensus rounds per step")
    ap.add_argument("--no-zenoh", action="store_true", help="the study without its real-process check")
    a = ap.parse_args()
    main(a.n, a.steps, a.out, a.topologies, a.rounds, not a.no_zenoh)
