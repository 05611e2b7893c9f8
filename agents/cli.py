"""The ``deepteams`` command: one entry point, one subcommand per job.

Exit codes: 0 success, 2 invalid input (one line on stderr), 1 a run that failed, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from deepteams.agents.argtypes import count
from deepteams.common.errors import ConfigError, DeepTeamsError

__all__ = ["main", "build_parser"]




def cmd_solve(args: argparse.Namespace) -> int:
    from deepteams.agents.scenario_tools import load_args
    from deepteams.common.runtime.results import save_trajectory
    from deepteams.common.simulate import simulate

    sc = load_args(args)
    res = simulate(sc, args.method)
    summary = res.summary(sc)
    summary["bounds_used"] = sc.rhc.bounds if sc.constrained else None  # docs/split.md
    written = save_trajectory(args.out, res.x, res.u, res.xbar, sc.s, sc.attacked_agents, summary) \
        if args.out else None
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{sc.name}: n={sc.n} T={sc.T} method={res.method} cost={res.cost:.10g} "
              f"max_violation={res.max_violation:.3g} wall={res.wall_s:.3f}s"
              + (f" -> {written}" if written else ""))
    return 0


FIGURE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg", "eps", "ps", "tif", "tiff", "webp")


def cmd_plot(args: argparse.Namespace) -> int:
    from deepteams.agents.plotting import plot_swarm
    from deepteams.common.runtime.results import Trajectory, load_trajectory

    suffix = os.path.splitext(args.out)[1].lower().lstrip(".")
    if suffix not in FIGURE_FORMATS:
        raise ConfigError("--out", f"expected a figure file ({', '.join('.' + f for f in FIGURE_FORMATS)}), "
                                   f"found {args.out!r}")
    src = args.source
    if os.path.isdir(src) and os.path.isfile(os.path.join(src, "trajectory.npz")):
        traj = load_trajectory(os.path.join(src, "trajectory.npz"))  # a run directory
    elif src.endswith(".npz"):
        traj = load_trajectory(src)
    elif src.endswith(".mcap") or os.path.isdir(src):  # a recording, or a run's segments
        from deepteams.broker.analysis import trajectory_from_log

        traj = trajectory_from_log(src)
    else:
        from deepteams.agents.scenario_tools import load_args
        from deepteams.common.simulate import simulate

        args.scenario = src
        sc = load_args(args)
        res = simulate(sc, args.method)
        traj = Trajectory(x=res.x, u=res.u, xbar=res.xbar, s=sc.s,
                          attacked=__import__("numpy").array(sc.attacked_agents, dtype=int),
                          meta=res.summary(sc))
    out = plot_swarm(traj, args.out, shown=args.shown)
    print(out)
    return 0


def scenario_help(default: str | None = None) -> str:
    from deepteams.agents.scenario_tools import scenario_help as text  # numpy: after main's BLAS

    return text(default)


def _add_solve(sub) -> None:
    p = sub.add_parser(
        "solve", help="run a scenario in one process (the in-process simulator)",
        description="Run every agent of a scenario in this process and report the team cost.",
    )
    p.add_argument("scenario", help=scenario_help())
    p.add_argument("--method", choices=("decomposed", "paper", "centralized"), default="decomposed",
                   help="decomposed: exact gauge (default); paper: Theorem 1 / Problems 3-4 as "
                        "printed; centralized: joint LQ or joint RHC over all agents")
    p.add_argument("--json", action="store_true",
                   help="print exactly one JSON object (cost, max_violation, n, T, method, wall_s)")
    p.add_argument("--out", metavar="FILE.npz",
                   help="write the trajectories x (T,n,d_x), u (T,n,d_u), xbar (T,d_x)")
    p.add_argument("--n", type=int, help="override the number of agents")
    p.add_argument("--steps", type=int, help="override the horizon T")
    p.set_defaults(func=cmd_solve)


def _add_plot(sub) -> None:
    p = sub.add_parser(
        "plot", help="draw the paper-style figure of a scenario, a trajectory file or a log",
        description="Figures 3/4 style: 30 robot paths, the center of mass (blue dotted), the "
                    "attacked robot (red dashed) and the target.",
    )
    p.add_argument("source", metavar="SOURCE",
                   help="SCENARIO (simulated with --method), FILE.npz, FILE.mcap, or RUN_DIR (its "
                        "trajectory.npz, else its recording)")
    p.add_argument("--out", required=True, metavar="FIG.png", help="output PNG file")
    p.add_argument("--method", choices=("decomposed", "paper", "centralized"), default="decomposed",
                   help="method used when SOURCE is a scenario")
    p.add_argument("--shown", type=count(1), default=30, help="number of robots drawn (default 30)")
    p.add_argument("--n", type=int, help="override the number of agents (scenario source)")
    p.add_argument("--steps", type=int, help="override the horizon T (scenario source)")
    p.set_defaults(func=cmd_plot)


def cmd_scenarios(args: argparse.Namespace) -> int:
    from deepteams.agents.scenario_tools import builtin_text, builtins

    if args.action == "show":
        sys.stdout.write(builtin_text(args.name))
        return 0
    rows = builtins()
    if args.json:
        print(json.dumps([{"name": name, "description": text} for name, text in rows]))
        return 0
    width = max(len(name) for name, _ in rows) + 2
    for name, text in rows:
        print(f"{name:<{width}}{text}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from deepteams.agents.scenario_tools import flag_overrides, load_args, problems

    found = problems(args.scenario, *flag_overrides(args))
    sc = None if found else load_args(args)
    if args.json:
        print(json.dumps({"scenario": args.scenario, "valid": not found,
                          "problems": [{"field": e.field, "problem": e.problem} for e in found],
                          **({"name": sc.name, "n": sc.n, "T": sc.T} if sc is not None else {})}))
    elif found:
        for e in found:
            print(f"{args.scenario}: {e}", file=sys.stderr)
    else:
        print(f"{args.scenario}: valid ({sc.name}, n={sc.n}, T={sc.T}, d_x={sc.d_x}, d_u={sc.d_u}, "
              f"{'constrained' if sc.constrained else 'unconstrained'})")
    return 2 if found else 0


def _add_scenarios(sub) -> None:
    p = sub.add_parser(
        "scenarios", help="the built-in scenarios: list them, or show one's TOML to start your own",
        description="List the built-in scenarios (name and what each is), or print one's TOML: "
                    "'deepteams scenarios show example1-constrained > mine.toml' starts a custom "
                    "scenario ('deepteams validate mine.toml' checks it).",
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    ls = actions.add_parser("list", help="name and one line per built-in scenario")
    ls.add_argument("--json", action="store_true",
                    help="print one JSON array of {name, description}")
    show = actions.add_parser("show", help="print a built-in scenario's TOML file")
    show.add_argument("name", help="a built-in name (see 'deepteams scenarios list')")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser(
        "validate", help="check a scenario file and report every problem at once",
        description="Load a scenario as every command does and print each problem on its own line "
                    "(field: what is wrong; 'did you mean' for a misspelt key). Exit 0 when it is "
                    "valid, 2 otherwise.",
    )
    p.add_argument("scenario", metavar="FILE", help=scenario_help())
    p.add_argument("--n", type=int, help="validate with this number of agents")
    p.add_argument("--steps", type=int, help="validate with this horizon T")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (scenario, valid, problems [{field, problem}], and "
                        "name, n, T when valid)")
    p.set_defaults(func=cmd_validate)


def _add_certs(sub) -> None:
    from deepteams.common.security.certs import add_subcommand

    add_subcommand(sub)


_REGISTRARS: list[Callable] = [_add_solve, _add_plot, _add_scenarios, _add_certs]


def register(fn: Callable) -> Callable:
    """Add a subcommand registrar (used by the runtime modules)."""
    _REGISTRARS.append(fn)
    return fn


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deepteams",
        description="Receding horizon control of very large swarms as deep structured teams "
                    "(Arabneydi & Aghdam, CDC 2021): in one process, or one process per agent "
                    "over Zenoh, recorded to MCAP.",
    )
    from deepteams import __version__

    parser.add_argument("--version", action="version", version=f"deepteams {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for fn in _REGISTRARS:
        fn(sub)
    _load_runtime_commands(sub)
    return parser


def _load_runtime_commands(sub) -> None:
    try:
        from deepteams.agents import commands
    except ImportError:  # pragma: no cover - only while the runtime is being built
        return
    commands.add_all(sub)


def _one_blas_thread() -> None:
    # Many processes on few cores: BLAS thread pools would fight each other. Must precede numpy.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _unknown_command(parser: argparse.ArgumentParser, argv: Sequence[str]) -> str | None:
    """'unknown command X; did you mean Y?' for a misspelt command, else None."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    word = next((w for w in argv if not w.startswith("-")), None)
    if word is None or word in sub.choices or argv[0].startswith("-"):
        return None
    from deepteams.agents.scenario_tools import did_you_mean

    guess = did_you_mean(word, sub.choices)
    return (f"deepteams: unknown command {word!r}" + (f"; did you mean {guess}?" if guess else "")
            + f" Commands: {', '.join(sub.choices)}")


def _zenoh_config(args) -> None:
    """``--zenoh-config``: checked now (exit 2 naming it), then read by every session's config,
    forked processes included (deepteams.common.runtime.bus.ZENOH_CONFIG_ENV)."""
    path = getattr(args, "zenoh_config", None)
    if path is None:
        return
    from deepteams.common.runtime.bus import ZENOH_CONFIG_ENV, user_config

    user_config(path)
    os.environ[ZENOH_CONFIG_ENV] = str(Path(path).resolve())


def _empty_value(argv: list[str]) -> str | None:
    """The first option given an empty value (``--out ''`` or ``--out=``), else None."""
    for j, a in enumerate(argv):
        if not a.startswith("--"):
            continue
        name, eq, value = a.partition("=")
        if (eq and not value) or (not eq and j + 1 < len(argv) and argv[j + 1] == ""):
            return name
    return None


def main(argv: Sequence[str] | None = None) -> int:
    _one_blas_thread()
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    unknown = _unknown_command(parser, argv)
    if unknown is not None:
        print(unknown, file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    flag = _empty_value(argv)
    if flag is not None:  # an empty path ("" is the current folder to pathlib): said, not written there
        print(f"deepteams {args.command}: {flag}: expected a value, found ''", file=sys.stderr)
        return 2
    try:
        _zenoh_config(args)
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"deepteams {args.command}: {exc}", file=sys.stderr)
        return 2
    except DeepTeamsError as exc:
        print(f"deepteams {args.command}: {exc}", file=sys.stderr)
        return 1
    except (FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError) as exc:
        # A path the command cannot use (an --out under a file, a folder where a file goes, no
        # write permission): the path and why, not a traceback.
        where = exc.filename if exc.filename is not None else "a path"
        print(f"deepteams {args.command}: cannot use {where}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"deepteams {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
