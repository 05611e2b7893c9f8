"""Per-agent time per step of the default construction (no rhc.bounds: the tight split with its
price, docs/split.md) and of the announced split against the paper's split, as ratios measured in
one run; with ``--costs``, the table of costs instead.

    .venv/bin/python benchmarks/bench_split.py [--scenario example1-constrained] [--rounds 7]
    .venv/bin/python benchmarks/bench_split.py --costs [--seeds 20]

What one agent process computes per step (common/controller.py, AgentController.act): the
global QP, its own local QP (with the announced split: the per-step boxes from the global plan
and the projection on its own box), and the combination. Each construction replays its own
closed-loop trajectory (from ``deepteams solve``) for agents 0, n/2 and n-1; the rounds alternate
step by step between the constructions so that all see the same load on a shared machine;
times are the CPU time of the calling thread. The figures are the medians over rounds of (time of
all steps, construction) / (time of all steps, reference).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from deepteams.common.bounds import check_guarantee  # noqa: E402
from deepteams.common.controller import AgentController  # noqa: E402
from deepteams.common.errors import ConfigError  # noqa: E402
from deepteams.common.generate import random_tables  # noqa: E402
from deepteams.common.scenario import builtin_names, from_dict, load, load_text  # noqa: E402
from deepteams.common.simulate import public_of, simulate  # noqa: E402


def _paper_split(sc):
    """The same scenario with the paper's construction (theorem3 where the file says so)."""
    bounds = "theorem3" if sc.rhc.bounds == "theorem3" else "theorem2"
    return bounds


def _controllers(sc, agents: list[int]) -> list[AgentController]:
    public = public_of(sc)
    return [AgentController(sc, public, "decomposed", float(sc.alpha[i]), float(sc.gamma[i]),
                            sc.r[i], agent=i) for i in agents]


def one_round(runs: dict, agents: list[int], first: str) -> dict[str, float]:
    """CPU seconds of AgentController.act per construction over all steps and the given agents.

    Fresh controllers; the first solve of each builds the QPs (setup is not a step). The two
    constructions alternate step by step (``first`` starts), so both see the same machine.
    """
    ctrls = {name: _controllers(sc, agents) for name, (sc, _, _) in runs.items()}
    for name, (_, x, xbar) in runs.items():
        for c, i in zip(ctrls[name], agents, strict=True):
            c.act(0, x[0, i], xbar[0])
    names = list(runs)
    order = names[names.index(first):] + names[:names.index(first)]
    spent = dict.fromkeys(runs, 0.0)
    T = next(iter(runs.values()))[0].T
    for k in range(T):
        for name in order:
            _, x, xbar = runs[name]
            for c, i in zip(ctrls[name], agents, strict=True):
                t = time.thread_time()
                c.act(k, x[k, i], xbar[k])
                spent[name] += time.thread_time() - t
    return spent


def _costs(sc, paper_bounds: str) -> dict[str, float | None]:
    """Team costs: paper split (lambda 0.5), announced (the file's lambda, else 0.1), centralized
    RHC, unconstrained LQ; None where a method refuses the scenario. Every constrained run must
    keep Problem 2 (checked)."""
    out: dict[str, float | None] = {}
    new_lam = sc.rhc.lam if sc.rhc.bounds == "announced" else 0.1
    runs = (
        ("paper", sc.replace(rhc=replace(sc.rhc, lam=0.5, bounds=paper_bounds)), "decomposed"),
        ("announced", sc.replace(rhc=replace(sc.rhc, lam=new_lam, bounds="announced")), "decomposed"),
        ("centralized", sc, "centralized"),
        ("lq", sc.replace(constraints=None), "decomposed"),
    )
    for name, scn, method in runs:
        try:
            if scn.constraints is not None:  # what loading the file would check, phase by phase
                for p in range(len(scn.phase_starts)):
                    check_guarantee(scn.for_phase(p))
            res = simulate(scn, method)
        except ConfigError:
            out[name] = None
            continue
        if name != "lq":
            assert res.max_violation <= 1e-9 and res.max_slack <= 1e-7, (sc.name, name, res.max_violation)
        out[name] = res.cost
    return out


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def _gap(v: float | None, ref: float | None) -> str:
    return "—" if v is None or ref is None else f"{100 * (v / ref - 1):+.1f} %"


def cost_table(seeds: int) -> None:
    print("| scenario | decomposed, paper split (λ = 0.5) | decomposed, announced | centralized RHC "
          "| unconstrained LQ | paper vs centralized | announced vs centralized |")
    print("|---|---|---|---|---|---|---|")
    for name in builtin_names():
        sc = load(name)
        if sc.constraints is None:
            continue
        paper_bounds = "theorem3" if name == "attack-leader" else "theorem2"
        c = _costs(sc, paper_bounds)
        print(f"| {name} | {_fmt(c['paper'])} | {_fmt(c['announced'])} | {_fmt(c['centralized'])} "
              f"| {_fmt(c['lq'])} | {_gap(c['paper'], c['centralized'])} "
              f"| {_gap(c['announced'], c['centralized'])} |")
    for theorem in ("theorem2", "theorem3"):
        gaps: dict[str, list[float]] = {"paper": [], "announced": []}
        for seed in range(seeds):
            tables = random_tables(np.random.default_rng(seed), n=10, T=20, H=5, constrained=theorem,
                                   recursively_feasible=True)
            sc = from_dict(tables, name=f"random-{seed}")
            c = _costs(sc, theorem)
            for k in gaps:
                gaps[k].append(c[k] / c["centralized"] - 1)
            if seed < 3:
                print(f"| random {theorem} #{seed} (n = 10, T = 20) | {_fmt(c['paper'])} "
                      f"| {_fmt(c['announced'])} | {_fmt(c['centralized'])} | {_fmt(c['lq'])} "
                      f"| {_gap(c['paper'], c['centralized'])} | {_gap(c['announced'], c['centralized'])} |")
        p, a = (100 * np.array(gaps[k]) for k in ("paper", "announced"))
        print(f"| random {theorem}, {seeds} seeds: mean (max) gap | | | | | {p.mean():+.1f} % "
              f"({p.max():+.1f} %) | {a.mean():+.1f} % ({a.max():+.1f} %) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--costs", action="store_true", help="print the README's cost table instead")
    ap.add_argument("--seeds", type=int, default=20, help="random scenarios per theorem (--costs)")
    args = ap.parse_args()
    if args.costs:
        cost_table(args.seeds)
        return
    base = load(args.scenario)
    paper = load(args.scenario, overrides={"rhc.bounds": _paper_split(base), "rhc.lambda": 0.5})
    new = load(args.scenario, overrides={"rhc.bounds": "announced"})
    default = load_text(_without_bounds(base.source), name=args.scenario)
    runs = {}
    for name, sc in (("paper", paper), ("announced", new), ("default", default)):
        res = simulate(sc, "decomposed")
        runs[name] = (sc, res.x, res.xbar)
    n = base.n
    agents = sorted({0, n // 2, n - 1})
    per: dict[str, list[float]] = {name: [] for name in runs}
    ratios: dict[str, list[float]] = {"announced / paper": [], "default / announced": []}
    for r in range(args.rounds):
        spent = one_round(runs, agents, list(runs)[r % len(runs)])
        for name in per:
            per[name].append(spent[name] / (len(agents) * base.T))
        ratios["announced / paper"].append(spent["announced"] / spent["paper"])
        ratios["default / announced"].append(spent["default"] / spent["announced"])
    us = {k: 1e6 * float(np.median(v)) for k, v in per.items()}
    print(f"{args.scenario}: n = {n}, T = {base.T}, H = {base.rhc.H}, agents {agents}, "
          f"{args.rounds} rounds (CPU time of the calling thread)")
    print(f"  per-agent time per step, paper split ({paper.rhc.bounds}, lambda 0.5): "
          f"{us['paper']:.1f} us")
    print(f"  per-agent time per step, announced (lambda {new.rhc.lam:g}): "
          f"{us['announced']:.1f} us")
    print(f"  per-agent time per step, default ({default.rhc.bounds}, lambda {default.rhc.lam:g}): "
          f"{us['default']:.1f} us")
    for key, vals in ratios.items():
        print(f"  ratio {key}: median {float(np.median(vals)):.3f} "
              f"(rounds {min(vals):.3f} .. {max(vals):.3f})")


def _without_bounds(text: str) -> str:
    """The scenario's TOML without its rhc.bounds and rhc.lambda lines: the default construction."""
    return "\n".join(line for line in text.splitlines()
                     if not line.strip().startswith(("bounds =", "lambda =")))


if __name__ == "__main__":
    main()
