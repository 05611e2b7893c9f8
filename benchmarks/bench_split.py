"""Per-agent time per step of the default construction (no rhc.bounds: the tight split with its
price, docs/split.md) and of the announced split against the paper's split, as ratios measured in
one run; with ``--costs``, the table of costs instead.

    .venv/bin/python benchmarks/bench_split.py [--scenario example1-constrained] [--rounds 7]
    .venv/bin/python benchmarks/bench_split.py --costs [--seeds 20]

What one agent process computes per step (common/control/controller.py, AgentController.agent_action): the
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

from deepteams.common.control.bounds import check_guarantee  # noqa: E402
from deepteams.common.control.controller import AgentController  # noqa: E402
from deepteams.common.errors import ConfigError  # noqa: E402
from deepteams.common.model.generate import random_tables  # noqa: E402
from deepteams.common.model.scenario import builtin_names, from_dict, load, load_text  # noqa: E402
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
    """CPU seconds of AgentController.agent_action per construction over all steps and the given agents.

    Fresh controllers; the first solve of each builds the QPs (setup is not a step). The two
    constructions alternate step by step (``first`` starts), so both see the same machine.
    """
    ctrls = {name: _controllers(sc, agents) for name, (sc, _, _) in runs.items()}
    for name, (_, x, xbar) in runs.items():
        for c, i in zip(ctrls[name], agents, strict=True):
            c.agent_action(0, x[0, i], xbar[0])
    names = list(runs)
    order = names[names.index(first):] + names[:names.index(first)]
    spent = dict.fromkeys(runs, 0.0)
    T = next(iter(runs.values()))[0].T
    for k in range(T):
        for name in order:
            _, x, xbar = runs[name]
            for c, i in zip(ctrls[name], agents, strict=True):
                t = time.thread_time()
                c.agent_action(k, x[k, i], xbar[k])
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


# ----------------------------------------------------------------------------- the gap table


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return repr(float(v)) if np.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def to_toml(tables: dict) -> str:
    """Scenario tables (as from_dict takes them) as TOML text, for ``deepteams solve FILE``."""
    top = [f"{k} = {_value(v)}" for k, v in tables.items() if not isinstance(v, dict | list)]
    out = top + [""]
    for key, v in tables.items():
        if isinstance(v, dict):
            out += [f"[{key}]"] + [f"{k} = {_value(x)}" for k, x in v.items()] + [""]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for row in v:
                out += [f"[[{key}]]"] + [f"{k} = {_value(x)}" for k, x in row.items()] + [""]
    return "\n".join(out)


def _deep_binding(tables: dict) -> dict:
    """Deep state box at half the agent box, deep action box at 0.3, Qbar = 20 I (a far target)."""
    c = tables["constraints"]
    for var, f in (("x", 0.5), ("u", 0.3)):
        c[f"{var}bar_min"] = [f * v for v in c[f"{var}_min"]]
        c[f"{var}bar_max"] = [f * v for v in c[f"{var}_max"]]
    tables["cost"]["Qbar"] = (20.0 * np.eye(len(tables["cost"]["Q"]))).tolist()
    return tables


def _three_populations(seed: int, theorem: str) -> dict:
    """A random scenario in three sub-populations (own A = a Q_o, B = I, Q, R), n = 9."""
    rng = np.random.default_rng(seed)
    t = random_tables(rng, n=9, T=20, H=5, constrained=theorem, recursively_feasible=True)
    d = len(t["dynamics"]["A"])
    pops = []
    for s in range(3):
        q, _ = np.linalg.qr(rng.standard_normal((d, d)))
        M, N = rng.standard_normal((d, d)), rng.standard_normal((d, d))
        pops.append({"name": f"p{s}", **({"agents": 3} if s < 2 else {}),
                     "A": (rng.uniform(0.4, 0.9) * q).tolist(), "B": np.eye(d).tolist(),
                     "Q": (M @ M.T / d + 0.2 * np.eye(d)).tolist(),
                     "R": (N @ N.T / d + 0.5 * np.eye(d)).tolist()})
    t["populations"] = pops
    return t


def gap_scenarios(seeds: int):
    """(name, TOML text without rhc.bounds) of the gap table: what `deepteams solve` loads."""
    for name in builtin_names():
        sc = load(name)
        if sc.constraints is not None:
            yield name, _without_bounds(sc.source)
    for theorem in ("theorem2", "theorem3"):
        for seed in range(seeds):
            t = random_tables(np.random.default_rng(seed), n=10, T=20, H=5, constrained=theorem,
                              recursively_feasible=True)
            del t["rhc"]["bounds"]  # the paper's lambda = 0.5 stays in the file
            yield f"{theorem}-{seed}", to_toml(t)
        for seed in range(seeds):
            t = _deep_binding(random_tables(np.random.default_rng(seed), n=10, T=20, H=5,
                                            constrained=theorem, recursively_feasible=True))
            del t["rhc"]
            yield f"{theorem}-deep-{seed}", to_toml(t)
        for seed in range(seeds):
            t = _three_populations(seed, theorem)
            del t["rhc"]["bounds"]
            yield f"{theorem}-3pop-{seed}", to_toml(t)


def gap_table(seeds: int, rounds: tuple[int, ...], write: str | None) -> None:
    """decomposed (default construction) / centralized RHC per scenario, with violations."""
    from pathlib import Path

    print("| scenario | bounds_used (lambda) | decomposed / centralized | violation (dec., cen.) | "
          + " | ".join(f"{r} rounds" for r in rounds) + " |")
    print("|---|---|---|---|" + "---|" * len(rounds))
    for name, text in gap_scenarios(seeds):
        if write:
            Path(write).mkdir(parents=True, exist_ok=True)
            (Path(write) / f"{name}.toml").write_text(text)
        sc = load_text(text, name=name)
        dec, cen = simulate(sc), simulate(sc, "centralized")
        more = []
        for r in rounds:
            if sc.rhc.bounds not in ("announced", "tight"):
                more.append("—")
                continue
            res = simulate(load_text(text + f"\n[rhc]\nrounds = {r}\n" if "[rhc]" not in text
                                     else text.replace("[rhc]", f"[rhc]\nrounds = {r}"), name=name))
            more.append(f"{res.cost / cen.cost:.4f}")
        print(f"| {name} | {sc.rhc.bounds} ({sc.rhc.lam:g}) | {dec.cost / cen.cost:.4f} "
              f"| {dec.max_violation:.1g}, {cen.max_violation:.1g} | " + " | ".join(more) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="example1-constrained")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--costs", action="store_true", help="print the README's cost table instead")
    ap.add_argument("--seeds", type=int, default=20, help="random scenarios per theorem (--costs)")
    ap.add_argument("--gaps", action="store_true",
                    help="the gap table of the default construction against the centralized RHC")
    ap.add_argument("--write", metavar="DIR", help="with --gaps: write each scenario as DIR/NAME.toml")
    args = ap.parse_args()
    if args.costs:
        cost_table(args.seeds)
        return
    if args.gaps:
        gap_table(min(args.seeds, 4), (1, 3), args.write)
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
