"""Subcommands for logs: ``record``, ``replay``, ``analyze`` and ``log recover``.

``add_log_commands(sub)`` adds them to the ``deepteams`` parser's subparsers (idempotent); they
run as ``deepteams record|replay|analyze|log recover`` with its exit codes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from deepteams.agents.argtypes import (
    add_zenoh_config,
    endpoint,
    port,
    run_id,
    seconds,
    seconds_or_zero,
    speed,
)
from deepteams.common.errors import ConfigError

__all__ = ["add_log_commands"]


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _existing(path: Path) -> Path:
    """An MCAP file (ConfigError, exit 2, for a missing file or one that is not MCAP)."""
    if not path.is_file():
        raise ConfigError(str(path), "no such file")
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ConfigError(str(path), "not an MCAP file (it does not start with the MCAP magic)")
    return path


def _new_file(path: Path, overwrite: bool, option: str = "--out") -> Path:
    """Where a command writes a file: ConfigError (exit 2) naming ``option`` if it is a
    directory, lies under a file, or exists without ``--overwrite``; its folder made."""
    if path.is_dir():
        raise ConfigError(option, f"{path} is a directory; give a file's path")
    if path.exists() and not overwrite:
        raise ConfigError(option, f"{path} exists; pass --overwrite to replace it")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(option, f"{parent} is a file, not a folder to write {path.name} in")
            break
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _recording(path: Path) -> Path:
    """A recording file, or a run directory holding its segments."""
    if path.is_dir():
        return path
    return _existing(path)


def cmd_record(args: argparse.Namespace) -> int:
    from deepteams.broker.recording.loop import record
    from deepteams.broker.recording.opening import RecorderOptions

    _new_file(Path(args.out), args.overwrite)
    text, name, overrides = "", "scenario", {}
    if args.scenario:
        from deepteams.common.model.scenario import load

        if args.n is not None:
            overrides["team.n"] = args.n
        if args.steps is not None:
            overrides["team.T"] = args.steps
        sc = load(args.scenario, overrides=overrides)
        text, name = sc.source, sc.name
    elif args.n is not None or args.steps is not None:
        raise ConfigError("--n/--steps", "override a scenario: give --scenario too")
    opts = RecorderOptions(
        run=args.run, connect=args.connect, out=args.out, scenario_text=text, scenario_name=name,
        overrides=overrides, report_path=args.report, quiet_s=args.quiet,
        finish_timeout=args.finish_timeout, mode=args.mode, listen=args.listen or [],
        wait_s=args.wait, overwrite=args.overwrite, foxglove_port=args.foxglove,
        params={"command": "deepteams record", "connect": args.connect}, until_stop=args.until_stop,
    )

    def ready(rec) -> None:
        live = f"; live on ws://127.0.0.1:{rec.live.port}" if rec.live is not None else ""
        print(f"recording deepteams/{args.run}/** to {args.out}{live} (Ctrl-C to finish)", flush=True)

    security = None
    if args.certs is not None:
        from deepteams.common.security import Security
        from deepteams.common.security.certs import RECORDER

        security = Security(args.certs, RECORDER)
    code = record(opts, on_ready=ready, security=security)
    if code == 0:
        from deepteams.broker.recording.layout import META_REPORT
        from deepteams.broker.recording.reader import read_metadata

        report = json.loads(read_metadata(args.out)[META_REPORT]["report"])
        t = report["totals"]
        print(f"{args.out}: {t['written']} samples on {t['channels']} channels, {t['missing']} missing "
              f"against {len(report['senders_reported'])} reports, {t['malformed']} malformed "
              f"({report['drain']} after {report['drain_s']:.2f} s)", flush=True)
    return code


def cmd_replay(args: argparse.Namespace) -> int:
    from deepteams.broker.replay import replay

    security = None
    if args.certs is not None:
        from deepteams.common.security import Security

        security = Security(args.certs, args.role or "server")
    elif args.role is not None:
        raise ConfigError("--role", "a role is a certificate: give --certs DIR too")
    counts = replay(_recording(args.file), speed=args.speed, loop=args.loop, topics=args.topics,
                    connect=args.connect, listen=[args.listen] if args.listen else None,
                    delay_s=args.delay, liveliness=not args.no_liveliness, security=security)
    print(f"replayed {sum(counts.values())} messages on {len(counts)} keys from {args.file}")
    return 0


def _human(res: dict) -> str:
    cost = "unavailable" if res["cost"] is None else f"{res['cost']:.10g}"
    viol = "unavailable" if res["max_violation"] is None else f"{res['max_violation']:.3g}"
    err = "n/a" if res["deep_state_error"] is None else f"{res['deep_state_error']:.3g}"
    lines = [
        f"{res['file']}: run {res['run']}, scenario {res['scenario']}, n={res['n']} T={res['T']}"
        f" ({'complete' if res['complete'] else str(res['states_missing']) + ' states missing'})",
        f"  cost {cost}  max_violation {viol}  deep-state error {err}",
        f"  {res['messages']} messages, {res['bytes']} bytes, {res['malformed']} malformed, "
        f"{res['missing']} missing against the senders' reports",
    ]
    if res.get("run_ended"):
        lines.append(f"  run: {res['run_ended']}")
    groups: dict[str, list[int]] = {}
    for key, t in res["traffic"].items():
        parts = key.split("/")
        if len(parts) > 3 and parts[2] in ("agent", "alive") and parts[3].isdigit():
            parts[3] = "*"
        g = groups.setdefault("/".join(parts[2:]), [0, 0, 0])
        g[0] += 1
        g[1] += t["messages"]
        g[2] += t["bytes"]
    lines.append(f"  {'channel':<22}{'keys':>6}{'messages':>10}{'bytes':>11}{'per step':>10}")
    for name, (k, m, b) in sorted(groups.items()):
        lines.append(f"  {name:<22}{k:>6}{m:>10}{b:>11}{m / max(res['T'], 1):>10.1f}")
    for e in res["events"][:10]:
        lines.append(f"  event [{e['kind']}] step {e['step']}: {e['text']}")
    if len(res["events"]) > 10:
        lines.append(f"  ... {len(res['events']) - 10} more events")
    return "\n".join(lines)


def cmd_analyze(args: argparse.Namespace) -> int:
    from deepteams.broker.analysis import analyze, scalars

    res = analyze(_recording(args.file))
    if args.out:
        from deepteams.broker.analysis import trajectory_from_log
        from deepteams.common.runtime.results import save_trajectory

        traj = trajectory_from_log(args.file)
        save_trajectory(args.out, traj.x, traj.u, traj.xbar, traj.s, traj.attacked, traj.meta)
    if args.json:
        print(json.dumps(scalars(res)))
    else:
        print(_human(res) + (f"\n  -> {args.out}" if args.out else ""))
    return 0


def cmd_log_recover(args: argparse.Namespace) -> int:
    from deepteams.broker.recording.recover import recover

    src = _existing(args.file)
    out = src.with_name(f"{src.stem}.recovered.mcap") if args.out is None else args.out
    report = recover(src, _new_file(out, args.overwrite))
    print(report)
    return 1 if report.chunks_discarded or report.messages_orphaned else 0


def add_log_commands(sub) -> None:
    """Add ``record``, ``replay``, ``analyze`` and ``log recover`` (once) to ``sub``."""
    if "record" in sub.choices:
        return
    from deepteams.common.runtime.bus import DEFAULT_ENDPOINT

    p = sub.add_parser(
        "record", help="record every message of a run to an MCAP file (Foxglove-readable)",
        description="Subscribe to deepteams/RUN/** and write every sample to FILE.mcap: the "
                    "decoded JSON and the raw payload per key, plus Foxglove scene, log and plot "
                    "channels. Ctrl-C (or SIGTERM) finishes the file after the senders' last "
                    "messages are in.",
    )
    p.add_argument("--connect", action="append", required=True, type=endpoint, metavar="ENDPOINT",
                   help="Zenoh router endpoint of the run, tcp/HOST:PORT (repeatable)")
    p.add_argument("--run", type=run_id, required=True, help="run id: records the keys deepteams/RUN/**")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.mcap", help="the MCAP file to write")
    p.add_argument("--scenario", help="the run's scenario (TOML file or built-in name), stored in the "
                                      "log so that `deepteams analyze` can compute the cost")
    p.add_argument("--n", type=int, help="the run's --n override of the scenario")
    p.add_argument("--steps", type=int, help="the run's --steps override of the scenario")
    p.add_argument("--mode", choices=("client", "peer", "router"), default="client",
                   help="Zenoh mode of the recorder (default client)")
    p.add_argument("--listen", action="append", type=endpoint, metavar="ENDPOINT",
                   help="endpoints to listen on (peer or router mode)")
    p.add_argument("--wait", type=seconds_or_zero, default=0.0, metavar="S",
                   help="keep trying to reach the router for S seconds, every 10-50 ms (default 0: "
                        "retry for 60 s, backing off to 1 s, as every deepteams client does)")
    p.add_argument("--quiet", type=seconds_or_zero, default=0.5, metavar="S",
                   help="on stop, wait until nothing arrived for S seconds (default 0.5)")
    p.add_argument("--finish-timeout", type=seconds, default=10.0, metavar="S",
                   help="on stop, wait at most S seconds for the senders' last messages (default 10)")
    p.add_argument("--until-stop", action="store_true",
                   help="also finish on the run's end (the cloud server's stop), after its senders' "
                        "last messages and, across hosts, what it missed from their journals")
    p.add_argument("--report", type=Path, metavar="FILE.json",
                   help="also write the closing report (written vs published per channel) here")
    p.add_argument("--overwrite", action="store_true", help="replace FILE.mcap if it exists")
    p.add_argument("--certs", type=Path, metavar="DIR",
                   help="mutual TLS as 'recorder' with the certificates of 'deepteams certs' in DIR "
                        "(DIR/ca.pem, recorder.pem, recorder.key); endpoints must be tls/HOST:PORT")
    p.add_argument("--foxglove", type=port, metavar="PORT",
                   help="also serve the channels live to Foxglove on ws://127.0.0.1:PORT (0: any free "
                        "port, printed when recording starts)")
    add_zenoh_config(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "replay", help="republish a recording onto Zenoh with its original timing",
        description="Publish the recorded raw payloads of FILE.mcap at their original keys, in "
                    "order, with the recorded gaps divided by --speed.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap|RUN_DIR",
                   help="a recording, or a run directory (every .mcap segment in it)")
    p.add_argument("--speed", type=speed, default=1.0, metavar="X",
                   help="time scale: 2 = twice as fast, 0 = as fast as possible (default 1)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl-C")
    p.add_argument("--topics", metavar="PATTERN",
                   help="replay only keys matching this glob, e.g. 'deepteams/*/cloud/*'")
    p.add_argument("--connect", action="append", type=endpoint, metavar="ENDPOINT",
                   help="router endpoint to publish to (repeatable); without it the replay is a "
                        f"router listening on --listen (default {DEFAULT_ENDPOINT})")
    p.add_argument("--listen", type=endpoint, metavar="ENDPOINT",
                   help="endpoint to listen on without --connect")
    p.add_argument("--delay", type=seconds_or_zero, default=0.0, metavar="S",
                   help="wait S seconds before the first message (let subscribers connect)")
    p.add_argument("--no-liveliness", action="store_true",
                   help="do not replay the recorded liveliness tokens")
    p.add_argument("--certs", type=Path, metavar="DIR",
                   help="mutual TLS with the certificates of 'deepteams certs' in DIR (the default "
                        "endpoint becomes tls/; subscribers need a certificate of the same CA)")
    p.add_argument("--role", metavar="NAME",
                   help="with --certs: whose certificate to use (default server)")
    add_zenoh_config(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "analyze", help="rebuild a run from its MCAP log: cost, violations, traffic",
        description="From the log alone: the trajectories, the team cost and the largest "
                    "constraint violation (exactly as the run's summary computes them), the "
                    "deep-state error, and messages and bytes per step per channel.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap|RUN_DIR",
                   help="a recording, or a run directory (every .mcap segment in it)")
    p.add_argument("--json", action="store_true",
                   help="print exactly one JSON object (cost, max_violation, deep_state_error, "
                        "traffic, events, ...; no arrays)")
    p.add_argument("--out", type=Path, metavar="FILE.npz",
                   help="also write the trajectories x, u, xbar (as `run --out` does)")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("log", help="maintenance of MCAP logs (recover)",
                       description="Maintenance of MCAP logs.")
    log_sub = p.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    r = log_sub.add_parser(
        "recover", help="rewrite a crashed (unfinished) log as a finished, indexed file",
        description="Keep every complete chunk of FILE (left by a killed recorder) and write "
                    "a valid, indexed MCAP file. Exit 1 if corrupt chunks had to be dropped.",
    )
    r.add_argument("file", type=Path, metavar="FILE", help="the unfinished MCAP file")
    r.add_argument("--out", type=Path, metavar="OUT",
                   help="where to write (default FILE's stem + .recovered.mcap)")
    r.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    r.set_defaults(func=cmd_log_recover)
