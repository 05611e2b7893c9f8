"""Subcommands of the distributed runtime: ``run``, ``broker``, ``agent``."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from deepteams.agents.argtypes import (
    add_zenoh_config,
    count,
    endpoint,
    port,
    positive,
    probability,
    run_id,
    seconds,
    seconds_or_zero,
)
from deepteams.agents.scenario_tools import scenario_help

__all__ = ["add_all", "run_options"]

DEFAULT_SCENARIO = "example1-constrained"
GLOBAL_SOLVERS = ("server", "agents")


def _global_solver_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--global-solver", choices=GLOBAL_SOLVERS, default="server",
                   help="broadcast mode: 'server' (default) solves the global problem once per step "
                        "and sends its solution with the deep state; 'agents': every agent solves "
                        "it itself, as in the paper (the same numbers, n times the work)")

TOPOLOGY_CHOICES = ("complete", "ring", "path", "star", "grid", "geometric", "knn", "erdos-renyi", "edges")
"""The communication graphs by name (deepteams.common.model.graphs.TOPOLOGIES; not imported
here, so the CLI starts without the graph code)."""


def _consensus_args(p: argparse.ArgumentParser, note: str = "") -> None:
    """The consensus options, one set for ``run``, ``broker`` and ``agent`` (across hosts every
    host and the broker are given the same: each builds the same graph and weights)."""
    g = p.add_argument_group("consensus mode", note or None)
    g.add_argument("--topology", default="ring", choices=TOPOLOGY_CHOICES,
                   help="communication graph (default ring); geometric/knn use the initial "
                        "positions")
    g.add_argument("--rounds", type=count(1), metavar="K", help="consensus rounds per control step")
    g.add_argument("--tol", type=positive, metavar="EPS",
                   help="instead of --rounds: rounds predicted for this relative error")
    g.add_argument("--max-rounds", type=count(1), default=10_000, metavar="K",
                   help="cap on the rounds chosen from --tol (default 10000)")
    g.add_argument("--weights", default="metropolis",
                   choices=("metropolis", "max-degree", "best-constant", "fastest"),
                   help="consensus weight design (default metropolis)")
    g.add_argument("--accel", choices=("none", "chebyshev"), default="none",
                   help="acceleration of the rounds: none (default) or chebyshev")
    g.add_argument("--radius", type=positive, help="geometric graph radius")
    g.add_argument("--knn", type=count(1), metavar="K", help="neighbours per agent of the knn graph")
    g.add_argument("--p", type=probability, help="edge probability of the Erdos-Renyi graph")
    g.add_argument("--edges", metavar="FILE", help="edge list file ('i j' per line, 0-based)")
    g.add_argument("--round-timeout", type=seconds, default=5.0, metavar="S",
                   help="seconds to wait for a neighbour's round before using its last value")


def consensus_config(args: argparse.Namespace):
    """The :class:`~deepteams.consensus.protocol.ConsensusConfig` of parsed consensus options
    (ConfigError naming the flag for a bad combination: --rounds or --tol is needed)."""
    from deepteams.common.errors import ConfigError
    from deepteams.consensus.protocol import ConsensusConfig

    if args.rounds is not None and args.tol is not None:
        raise ConfigError("--tol", "give --rounds K or --tol EPS, not both (--rounds fixes the rounds; "
                                   "the tolerance would be ignored)")
    return ConsensusConfig(
        topology=args.topology, weights=args.weights, accel=None if args.accel == "none" else args.accel,
        rounds=args.rounds, tol=args.tol, max_rounds=args.max_rounds, radius=args.radius, k=args.knn,
        p=args.p, edges=args.edges, round_timeout=args.round_timeout,
    )


def _load(args: argparse.Namespace):
    from deepteams.agents.scenario_tools import load_args

    return load_args(args)


def _human(summary: dict) -> str:
    cost = summary["cost"]
    lines = [
        f"{summary['scenario']} ({summary['mode']}, {summary['status']}): n={summary['n']} "
        f"T={summary['T']}",
        f"  cost {cost:.10g}  max_violation {summary['max_violation']:.3g}" if cost is not None
        else "  cost unavailable (incomplete run)",
        f"  wall {summary['wall_s']:.2f} s, launch {summary['launch_s'] or float('nan'):.2f} s, "
        f"{summary['steps_per_s'] or float('nan'):.1f} steps/s",
        f"  {summary['messages']} messages, {summary['bytes']} bytes, "
        f"{summary['stragglers']} stragglers",
        _recording_line(summary.get("recording")),
        f"  -> {summary['run_dir']}",
    ]
    if summary.get("error"):
        lines.append(f"  error: {summary['error']}")
    return "\n".join(lines)


def _recording_line(rec: dict | None) -> str:
    if not rec:
        return "  not recorded"
    if "error" in rec:
        return f"  recording: {rec['error']}"
    return (f"  recorded {rec['written']} messages to {rec['file']} ({rec['missing']} missing "
            f"against the senders' reports{'' if rec['complete'] else ', INCOMPLETE'})")


STEP_TIMEOUT_S = 5.0
STEP_TIMEOUT_S_PER_AGENT = 0.002
REGISTER_TIMEOUT_S = 60.0
REGISTER_TIMEOUT_S_PER_AGENT = 0.01


def run_step_timeout(given: float | None, n: int) -> float:
    """``deepteams run``'s step timeout: ``--step-timeout`` if given, else 5 s or 2 ms per agent,
    whichever is more (a step of 10^4 grouped agents takes 2-3 s on 2 cores; a fixed 5 s made
    stragglers of a slow machine's steps, and a run with stragglers is no longer exact)."""
    return given if given is not None else max(STEP_TIMEOUT_S, STEP_TIMEOUT_S_PER_AGENT * n)


def run_register_timeout(n: int) -> float:
    """How long ``deepteams run``'s server waits for every agent to register: 60 s or 10 ms per
    agent, whichever is more (10^4 grouped agents were seen registering in 8-60 s here)."""
    return max(REGISTER_TIMEOUT_S, REGISTER_TIMEOUT_S_PER_AGENT * n)


def run_options(args: argparse.Namespace, sc):
    """The :class:`RunOptions` of ``deepteams run``'s parsed arguments (also the Python API's
    ``deepteams.run``, which fills the same namespace from its keywords)."""
    from deepteams.agents.supervisor import RunOptions

    consensus = consensus_config(args) if args.mode == "consensus" else None
    return RunOptions(
        scenario=sc, mode=args.mode, method=args.method, out=args.out, run=args.run,
        listen=args.listen, step_timeout=run_step_timeout(args.step_timeout, sc.n),
        register_timeout=run_register_timeout(sc.n), period=args.period,
        progress=not args.no_progress and not args.json, timeout=args.timeout,
        consensus=consensus, record=not args.no_record, foxglove=args.foxglove,
        secure=args.secure, certs=args.certs, restarts=args.restarts, nemesis=args.nemesis,
        agents_per_process=args.agents_per_process, extra={"on_loss": args.on_loss},
        global_solver=args.global_solver,
    )


def cmd_run(args: argparse.Namespace) -> int:
    from deepteams.agents.supervisor import supervise

    summary = supervise(run_options(args, _load(args)))
    if args.json:
        print(json.dumps(summary))
    else:
        print(_human(summary))
    if summary["status"] == "interrupted":  # 128 + the signal: SIGINT 130, SIGTERM 143, SIGHUP 129
        return 128 + int(getattr(signal.Signals, summary.get("signal") or "SIGINT", signal.SIGINT))
    return 0 if summary["status"] == "finished" else 1  # stopped, failed: 1


def cmd_study(args: argparse.Namespace) -> int:
    from deepteams.agents.study import StudyOptions, run_study

    sc = _load(args)
    overrides = []
    if args.n is not None:
        overrides += ["--n", str(args.n)]
    if args.steps is not None:
        overrides += ["--steps", str(args.steps)]
    accels = tuple(None if a == "none" else a for a in args.accel)
    rows = run_study(StudyOptions(
        scenario=sc, scenario_arg=args.scenario, out=args.out, topologies=tuple(args.topologies),
        rounds=tuple(args.rounds), weights=tuple(args.weights), accels=accels, knn=args.knn,
        radius=args.radius, p=args.p, zenoh=not args.no_zenoh, zenoh_rounds=args.zenoh_rounds,
        progress=not args.no_progress, overrides=tuple(overrides),
    ))
    print(f"{len(rows)} configurations -> {args.out / 'study.csv'}, {args.out / 'tradeoff.png'}, "
          f"{args.out / 'study.json'}")
    failed = [r for r in rows if r.get("error")]
    if failed:  # the study went on without them: which could not run, and why (the error column)
        print(f"  {len(failed)} could not run, e.g. {failed[0]['topology']} K={failed[0]['rounds']}: "
              f"{failed[0]['error']}")
    for r in rows:
        if r["source"] == "zenoh" and not r.get("error"):
            print(f"  zenoh check {r['topology']} K={r['rounds']}: cost {r['cost']:.10g}, "
                  f"|zenoh - in-process| = {r['zenoh_cost_diff']:.2e}")
    return 0


def _default_endpoint(given: str | None, certs: Path | None) -> str:
    """The given endpoint, else the default one (``tls/`` with certificates)."""
    from deepteams.common.runtime.bus import DEFAULT_ENDPOINT
    from deepteams.common.security import tls_endpoint

    if given is not None:
        return given
    return tls_endpoint(DEFAULT_ENDPOINT) if certs is not None else DEFAULT_ENDPOINT


def _not_finished(out: Path | None) -> None:
    """ConfigError unless ``out`` is new or holds a run that did not finish: a server there
    resumes an interrupted run from its journal, but would replace a finished run's outputs."""
    from deepteams.common.errors import ConfigError
    from deepteams.common.runtime.rundir import RunDir

    if out is None or not RunDir(out).summary.exists():
        return
    try:
        done = json.loads(RunDir(out).summary.read_text())
    except (OSError, ValueError):
        return
    if isinstance(done, dict) and done.get("status") == "finished":
        raise ConfigError("--out", f"{out} holds a finished run ({done.get('run', '?')}): its summary, "
                                   "trajectory and journals would be replaced; choose another --out")


def cmd_broker(args: argparse.Namespace) -> int:
    from deepteams.broker.server import BrokerOptions, serve

    _not_finished(args.out)
    sc = _load(args)
    if args.mode == "consensus":
        from deepteams.broker.collector import CollectorOptions, collect

        return collect(CollectorOptions(
            scenario=sc, run=args.run, consensus=consensus_config(args),
            listen=[] if args.connect else [_default_endpoint(args.listen, args.certs)],
            connect=args.connect or [], out=args.out, certs=args.certs, method=args.method,
            register_timeout=args.register_timeout))
    return serve(BrokerOptions(
        scenario=sc, run=args.run, listen=[_default_endpoint(args.listen, args.certs)],
        connect=args.connect or [], step_timeout=run_step_timeout(args.step_timeout, sc.n),
        register_timeout=args.register_timeout, period=args.period, out=args.out,
        certs=args.certs, outputs=args.out is not None, method=args.method,
        global_solver=args.global_solver, groups=_groups(args, sc.n), say_failure=True,
    ))


def _groups(args: argparse.Namespace, n: int) -> list[tuple[int, int]]:
    """``deepteams broker --groups SPEC``: every host's batched groups, for the access control."""
    from deepteams.common.security.certs import parse_groups

    return parse_groups(args.groups, n) if args.groups else []


def cmd_agent(args: argparse.Namespace) -> int:
    from deepteams.agents.agent import AgentOptions, run_agent

    sc = _load(args)
    if args.id is not None and not 0 <= args.id < sc.n:
        from deepteams.common.errors import ConfigError

        raise ConfigError("--id", f"expected an agent id in 0..{sc.n - 1}, found {args.id}")
    from deepteams.common.security import plain_endpoint, tls_endpoint

    connect = _default_endpoint(args.connect, args.certs)
    consensus = consensus_config(args) if args.mode == "consensus" else None
    if args.certs is None:
        plain_endpoint(connect, "--connect")
    else:
        tls_endpoint(connect, "--connect", strict=True)
    if args.ids is not None:
        from deepteams.agents.host import HostOptions, parse_ids, run_host

        return run_host(HostOptions(
            scenario=sc, ids=parse_ids(args.ids, sc.n), run=args.run, connect=connect,
            out=args.out if args.out is not None else Path("logs") / args.run, method=args.method,
            certs=args.certs, restarts=args.restarts, agents_per_process=args.agents_per_process,
            mode=args.mode, consensus=consensus))
    if consensus is not None:
        from deepteams.agents.host import consensus_peer

        return consensus_peer(sc, args.id, args.run, connect, consensus, out=args.out,
                              certs=args.certs, method=args.method)()
    return run_agent(AgentOptions(scenario=sc, agent=args.id, run=args.run,
                                  connect=[connect], method=args.method, out=args.out,
                                  certs=args.certs, mode=args.mode))


def _certs_arg(p: argparse.ArgumentParser, role: str) -> None:
    p.add_argument("--certs", type=Path, metavar="DIR",
                   help=f"mutual TLS with the certificates of 'deepteams certs' in DIR (this "
                        f"process uses DIR/ca.pem and {role}); endpoints must then be tls/HOST:PORT")


def _common(p: argparse.ArgumentParser, scenario_required: bool = True) -> None:
    if scenario_required:
        p.add_argument("scenario", help=scenario_help())
    p.add_argument("--n", type=int, help="override the number of agents")
    p.add_argument("--steps", type=int, help="override the horizon T")


def add_all(sub) -> None:
    from deepteams.broker.logcli import add_log_commands
    from deepteams.common.runtime.bus import DEFAULT_ENDPOINT

    add_log_commands(sub)

    p = sub.add_parser(
        "run", help="run a scenario with one OS process per agent over Zenoh (the main job)",
        description="Start the cloud server and n agent processes on this machine, run the "
                    "scenario, write RUN_DIR/summary.json and RUN_DIR/trajectory.npz, and stop "
                    "everything (also on Ctrl-C or when a process fails).",
    )
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=scenario_help(DEFAULT_SCENARIO))
    p.add_argument("--n", type=int, help="override the number of agents")
    p.add_argument("--steps", type=int, help="override the horizon T")
    p.add_argument("--mode", default="broadcast", choices=("broadcast", "consensus", "predicted"),
                   help="how agents learn the deep state (Section 3C): broadcast by the cloud "
                        "server; consensus rounds among neighbours (no server); predicted from "
                        "the global plan after registration (no communication)")
    _consensus_args(p)
    p.add_argument("--method", choices=("decomposed", "paper"), default="decomposed",
                   help="gauge of the local/global problems (default: the exact one)")
    _global_solver_arg(p)
    p.add_argument("--out", type=Path, metavar="RUN_DIR",
                   help="output folder (default logs/<run id>)")
    p.add_argument("--run", type=run_id, help="run id: the Zenoh keys live under deepteams/<run>/ "
                                 "(default: a fresh one)")
    p.add_argument("--listen", type=endpoint, metavar="ENDPOINT",
                   help="the cloud server's Zenoh endpoint (default: a free loopback TCP port)")
    p.add_argument("--step-timeout", type=seconds, default=None, metavar="S",
                   help="seconds the server waits for a step's states before using stragglers' "
                        "last values (default 5, or 2 ms per agent if more)")
    p.add_argument("--period", type=seconds_or_zero, default=0.0, metavar="S",
                   help="real-time pacing: seconds per control step (default 0: lockstep, as "
                        "fast as possible)")
    p.add_argument("--timeout", type=seconds, default=600.0, metavar="S",
                   help="give up the whole run after this many seconds (default 600)")
    p.add_argument("--json", action="store_true",
                   help="print exactly one JSON object (cost, max_violation, n, T, mode, wall_s, "
                        "steps_per_s, launch_s, messages, bytes, ...)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--no-record", action="store_true",
                   help="do not record the traffic to RUN_DIR/run.mcap")
    p.add_argument("--agents-per-process", type=count(1), default=1, metavar="K",
                   help="scale studies: K agents share one process and one Zenoh session, each "
                        "with its own keys, messages, controller and plant (default 1: one process "
                        "per agent; broadcast and predicted modes)")
    g = p.add_argument_group("faults")
    g.add_argument("--restarts", type=count(0), default=3, metavar="N",
                   help="restart a crashed agent up to N times (broadcast and consensus modes); it "
                        "resumes from its last reported step and the run stays exact; the cloud "
                        "server and the recorder get N restarts each too (default 3)")
    g.add_argument("--on-loss", choices=("continue", "fail"), default=None,
                   help="an agent that dies with its restarts used up: 'continue' (default) removes "
                        "it from the team as a new phase (n, mu, alphabar and the bounds of the "
                        "agents left) and the run finishes; 'fail' fails the run. Broadcast mode "
                        "only: consensus and predicted runs fail on a loss and refuse 'continue'")
    g.add_argument("--nemesis", metavar="SPEC",
                   help="inject faults, seeded: 'seed=1,kill-agents=10', 'kill-agent=I@STEP', "
                        "'pause-agent=I@STEP:SECONDS', 'kill-server@STEP' (broadcast mode), "
                        "'kill-recorder@STEP'; comma-separated (see docs/faults.md)")
    p.add_argument("--foxglove", type=port, metavar="PORT",
                   help="serve the recorded channels live on the Foxglove WebSocket protocol on "
                        "127.0.0.1:PORT (0: a free port, printed), to watch the swarm move; "
                        "combine with --period to slow the run down to watching speed")
    g = p.add_argument_group("security")
    g.add_argument("--secure", action="store_true",
                   help="mutual TLS on every link (tls/ endpoints) and default-deny access "
                        "control per role: agent i may publish only its own keys, and receives "
                        "only the server's (see docs/security.md)")
    g.add_argument("--certs", type=Path, metavar="DIR",
                   help="the certificates of 'deepteams certs DIR --n N' (implies --secure; "
                        "default: made into RUN_DIR/certs)")
    add_zenoh_config(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "study", help="communication versus consensus: a grid of configurations, CSV and plots",
        description="Run the broadcast and predicted baselines and a grid of consensus "
                    "configurations; write DIR/study.csv (one row per configuration) and "
                    "DIR/tradeoff.png. Grid points use the in-process twin of the protocol; one "
                    "point per topology also runs over real Zenoh processes to check it.",
    )
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=scenario_help(DEFAULT_SCENARIO))
    p.add_argument("--n", type=int, help="override the number of agents")
    p.add_argument("--steps", type=int, help="override the horizon T")
    p.add_argument("--topologies", nargs="+", default=["ring", "grid", "star", "knn", "geometric"],
                   choices=TOPOLOGY_CHOICES, metavar="TOPOLOGY",
                   help="topologies of the grid (default: ring grid star knn geometric; "
                        "complete is available but its n^2 Zenoh links are slow to set up)")
    p.add_argument("--rounds", nargs="+", type=count(1), default=[1, 2, 5, 10, 20, 50],
                   help="rounds per step of the grid (default 1 2 5 10 20 50)")
    p.add_argument("--weights", nargs="+", default=["metropolis"],
                   choices=("metropolis", "max-degree", "best-constant", "fastest"),
                   help="weight designs of the grid (default metropolis)")
    p.add_argument("--accel", nargs="+", default=["none", "chebyshev"],
                   choices=("none", "chebyshev"), help="accelerations (default: none chebyshev)")
    p.add_argument("--knn", type=count(1), default=4, help="k of the knn topology (default 4)")
    p.add_argument("--radius", type=positive, default=0.6,
                   help="radius of the geometric topology (default 0.6)")
    p.add_argument("--p", type=probability, help="edge probability of erdos-renyi")
    p.add_argument("--zenoh-rounds", type=count(1),
                   help="one K for the real-process check of every topology (default: every K of "
                        "the grid on the first topology, the smallest K > 1 on the others)")
    p.add_argument("--no-zenoh", action="store_true",
                   help="skip the real-process check (in-process grid only)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    add_zenoh_config(p)
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "broker", help="the cloud server alone (Zenoh router), for multi-machine runs",
        description="Collect registrations, publish the public parameters, then aggregate and "
                    "broadcast the deep state every step. Opens Zenoh in router mode on --listen "
                    "(no separate zenohd needed), or connects to an external router with "
                    "--connect. With --mode consensus it is the router of a consensus run across "
                    "hosts instead: no aggregate, every peer's rounds pass through it to its "
                    "neighbours, and --out holds the summary and trajectory of the peers' results "
                    "(received over Zenoh), as 'deepteams run --mode consensus' writes them.",
    )
    _common(p)
    p.add_argument("--mode", choices=("broadcast", "consensus"), default="broadcast",
                   help="broadcast (default): the cloud server; consensus: the router and the "
                        "results' collector of 'deepteams agent --mode consensus' hosts (give it "
                        "the run's consensus options below, the same as every host's)")
    _consensus_args(p, "with --mode consensus: the run's graph and rounds, the same on every host")
    p.add_argument("--run", type=run_id, required=True, help="run id shared by the broker and its agents")
    p.add_argument("--listen", type=endpoint, metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT}, with --certs "
                        "its tls/ twin; use tls/0.0.0.0:PORT with --certs to accept other "
                        "machines)")
    p.add_argument("--connect", action="append", type=endpoint, metavar="ENDPOINT",
                   help="connect to an external Zenoh router instead of being one")
    p.add_argument("--step-timeout", type=seconds, default=None, metavar="S",
                   help="seconds the server waits for a step's states before using stragglers' "
                        "last values (default 5, or 2 ms per agent if more, as in 'run')")
    p.add_argument("--register-timeout", type=seconds, default=120.0, metavar="S",
                   help="how long to wait for all n registrations (default 120); with --mode "
                        "consensus: for every peer to appear, and at most this long without any "
                        "peer's message before giving up")
    p.add_argument("--method", choices=("decomposed", "paper"), default="decomposed",
                   help="the agents' gauge: the global solution is sent for this method only "
                        "(agents of another method solve the global problem themselves)")
    _global_solver_arg(p)
    p.add_argument("--period", type=seconds_or_zero, default=0.0, metavar="S",
                   help="real-time pacing in seconds per step (default 0)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="write DIR/summary.json (the server's own summary under 'server') and "
                        "DIR/trajectory.npz (x, u, xbar as 'deepteams run' writes them) from the "
                        "states the server received; its journal goes to DIR/state. With --mode "
                        "consensus: from the peers' results (asked of each over Zenoh), which it "
                        "keeps in DIR/state")
    _certs_arg(p, "server.pem/server.key; as a router it enforces access control per role")
    p.add_argument("--groups", metavar="SPEC",
                   help="with --certs: every host's batched groups ('deepteams agent --ids ... "
                        "--agents-per-process K'), ranges a-b like 0-499,500-999; each speaks as "
                        "group-<a>-<b> ('deepteams certs --groups SPEC') on its own keys only")
    add_zenoh_config(p)
    p.set_defaults(func=cmd_broker)

    p = sub.add_parser(
        "agent", help="one agent process, for multi-machine runs",
        description="Register with the cloud server, then every step receive the deep state, "
                    "solve the local and global problems, apply u_i, publish x_i.",
    )
    _common(p)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", type=count(0), help="one agent in this process, 0..n-1")
    who.add_argument("--ids", metavar="SPEC",
                     help="this host's agents, ids and ranges (0-9 or 0,3,5-7): one process each "
                          "(or --agents-per-process), a crashed one restarted as 'deepteams run' does; "
                          "pids.json and the journals in --out; exit 0 when all finished")
    p.add_argument("--restarts", type=count(0), default=3, metavar="N",
                   help="with --ids: restart a crashed agent up to N times, exactly (default 3)")
    p.add_argument("--agents-per-process", type=count(1), default=1, metavar="K",
                   help="with --ids: K consecutive agents per process (default 1)")
    p.add_argument("--mode", choices=("broadcast", "predicted", "consensus"), default="broadcast",
                   help="broadcast (default) or predicted, as the broker's run; consensus: peers "
                        "of a 'deepteams broker --mode consensus' run (the same consensus options "
                        "as the broker's), every link through its router at --connect")
    _consensus_args(p, "with --mode consensus: the run's graph and rounds, the same as the broker's")
    p.add_argument("--run", type=run_id, required=True, help="run id shared with the broker")
    p.add_argument("--connect", type=endpoint, metavar="ENDPOINT",
                   help=f"the broker's Zenoh endpoint, tcp/HOST:PORT or with --certs tls/HOST:PORT "
                        f"(default {DEFAULT_ENDPOINT}, or its tls/ twin)")
    p.add_argument("--method", choices=("decomposed", "paper"), default="decomposed",
                   help="gauge of the local/global problems")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="the agents' journals (DIR/state, their results in them) and, with --ids, "
                        "DIR/pids.json (default with --ids: logs/<run>)")
    _certs_arg(p, "agent-<id>.pem/agent-<id>.key")
    add_zenoh_config(p)
    p.set_defaults(func=cmd_agent)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(1)
