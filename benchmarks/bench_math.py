"""Print: the median local QP update-and-solve time, and decomposed vs centralized RHC step time.

    .venv/bin/python benchmarks/bench_math.py [--sizes 10 100 1000]

Figures are ratios measured in the same run (the machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from deepteams.common.control.centralized import CentralizedRHC  # noqa: E402
from deepteams.common.control.controller import (  # noqa: E402
    GlobalPolicy,
    boxes_for,
    local_rhc_factory,
    make_gauge_for,
)
from deepteams.common.control.gauge import deep  # noqa: E402
from deepteams.common.model.scenario import load  # noqa: E402
from deepteams.common.simulate import public_of  # noqa: E402


def local_qp_median_us(repeats: int = 3000) -> float:
    sc = load("example1-constrained")
    public = public_of(sc)
    gauge = make_gauge_for(public, "decomposed")
    boxes = boxes_for(sc, gauge, public)
    loc = local_rhc_factory(sc, boxes, kappa=gauge.kappa(sc.alpha, sc.gamma))(0)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        dx = rng.uniform(-1, 1, 2)
        t = time.perf_counter()
        loc.local_action(0, dx, np.zeros(2))  # H = 10, d_x = d_u = 2: 20 variables
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e6)


def step_times(n: int, steps: int) -> tuple[float, float]:
    sc = load("example1-constrained", overrides={"team.n": n})
    public = public_of(sc)
    gauge = make_gauge_for(public, "decomposed")
    boxes = boxes_for(sc, gauge, public)
    make = local_rhc_factory(sc, boxes, kappa=gauge.kappa(sc.alpha, sc.gamma))
    locs = [make(i) for i in range(n)]
    glob = GlobalPolicy(sc, gauge, boxes)
    kappa = gauge.kappa(sc.alpha, sc.gamma)
    x = sc.x0.copy()
    dec = []
    for k in range(steps):
        t = time.perf_counter()
        xbar = deep(x, sc.alpha)
        vbar = glob.global_action(k, xbar)
        dx = x - kappa[:, None] * xbar
        u = np.stack([loc.local_action(k, dx[i], np.zeros(2)) for i, loc in enumerate(locs)]) + vbar
        dec.append(time.perf_counter() - t)
        x = x + u
    cen_ctrl = CentralizedRHC(sc)
    cen_ctrl.team_action(0, sc.x0)  # build the sparse QP once: setup is not a step
    x = sc.x0.copy()
    cen = []
    for k in range(steps):
        t = time.perf_counter()
        u = cen_ctrl.team_action(k, x)
        cen.append(time.perf_counter() - t)
        x = x + u
    return float(np.median(dec)), float(np.median(cen))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    print(f"local QP update-and-solve (H=10, d=2, piqp dense): median {local_qp_median_us():.1f} us")
    print(f"{'n':>6} {'decomposed step':>16} {'centralized step':>17} {'centralized/decomposed':>23}")
    for n in args.sizes:
        d, c = step_times(n, args.steps)
        print(f"{n:>6} {d * 1e3:>13.2f} ms {c * 1e3:>14.2f} ms {c / d:>22.1f}x")


if __name__ == "__main__":
    main()
