"""``deepteams run``: launch the cloud server and n agent processes, watch, summarize, clean up.

The supervisor imports everything and loads the scenario once, then forks each process before
any Zenoh session exists (a fork starts an agent in milliseconds; a fresh interpreter takes
~0.4 s). Children die with the supervisor (PR_SET_PDEATHSIG); on SIGINT/SIGTERM, or when any
child fails, every child is stopped, and none is left behind.

The end of a recorded broadcast run: the cloud server, whose router every client goes through,
says b"E" once the run is over and holds the router open (broker/server.py ``Broker.hold``);
when every agent has exited (each after its closing Report), the recorder is stopped and drains,
and only then the server. Closing the router earlier lost the Reports of agents still without
CPU (n = 1000 on 2 cores) and what was on its way to the recorder: the recording was incomplete.

``secure`` (``deepteams run --secure [--certs DIR]``): every endpoint is ``tls/`` with mutual
TLS, each process holds its own role's certificate (made into RUN_DIR/certs when no DIR is
given), the server's router enforces default-deny access control per role, and in consensus
mode each peer admits neighbour j only on ``agent/<j>/**`` (deepteams.common.security). The
trajectory is the plain run's, bit for bit.

Permanent loss (``--on-loss``, in ``RunOptions.extra["on_loss"]``): an agent that dies with its
``--restarts`` used up fails the run (``fail``) or, with ``continue`` (the default in broadcast
mode), leaves the team: the cloud server removes it from the earliest step it has not broadcast
as a new phase (n, mu, alphabar and the bounds of the agents present; broker/server.py) and the
run finishes; the summary counts the agents present at each step (agents/summary.py).
Consensus and predicted runs have no server to announce a new phase: a loss fails them, and an
explicit ``--on-loss continue`` is refused at the start.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import select
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from deepteams.agents.fault_kinds import Supervised, reap, recorder_exited
from deepteams.agents.faults import RECORDER, SERVER, Faults, Nemesis, NemesisEvent, parse_nemesis
from deepteams.agents.group import groups, run_group
from deepteams.agents.processes import (
    MODES,
    Children,
    RunOptions,
    agent_pids,
    consensus_endpoints,
    exited,
    fork_child,
    fork_consensus,
    fork_recorder,
    local_endpoint,
    new_run_id,
    recorder_finish_base_s,
    recording_totals,
    secure_certs,
    server_hold_s,
    stop_recorder,
    wait_ready,
)
from deepteams.agents.summary import hung_faults, summarize
from deepteams.agents.topology import run_topology
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.runtime.bus import free_endpoint
from deepteams.common.runtime.files import replace_text
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import recording_report
from deepteams.common.security import plain_endpoint, tls_endpoint
from deepteams.common.structures import TeamStructure, structure_of
from deepteams.common.wire import Keys

if TYPE_CHECKING:
    from deepteams.consensus.protocol import Topology

__all__ = ["RunOptions", "supervise", "new_run_id", "ON_LOSS", "on_loss_policy"]

ON_LOSS = ("continue", "fail")


def on_loss_policy(opts: RunOptions, structure: TeamStructure) -> bool:
    """True when a permanent loss removes the agent (--on-loss continue), False when it fails
    the run. ConfigError (exit 2) for an explicit continue that this run cannot do."""
    on_loss = opts.extra.get("on_loss")
    if on_loss is not None and on_loss not in ON_LOSS:
        raise ConfigError("--on-loss", f"expected one of {', '.join(ON_LOSS)}, found {on_loss!r}")
    if on_loss == "fail":
        return False
    if opts.mode != "broadcast":
        if on_loss == "continue":
            why = ("consensus peers have no cloud server to announce a new phase (n and the "
                   "neighbours' weights would change)" if opts.mode == "consensus" else
                   "predicted agents hear nothing after registration, so no new phase reaches them")
            raise ConfigError("--on-loss", f"continue needs broadcast mode: {why}; use --on-loss fail")
        return False
    if not structure.supports_loss:
        if on_loss == "continue":
            structure.check_team(0, ())  # says which kinds can
        return False  # the default for a kind that cannot: fail, as --on-loss fail
    return True


def _nemesis_of(opts: RunOptions, n: int, T: int) -> list[NemesisEvent]:
    """The nemesis's events, each with a process of this run to act on (before: kill-server in
    consensus mode, which has no cloud server, or kill-recorder without a recorder did nothing,
    and kill-server in predicted mode, whose server is not restarted, failed the run)."""
    events = parse_nemesis(opts.nemesis, n, T)
    for e in events:
        if e.target == SERVER and opts.mode != "broadcast":
            why = "has no cloud server" if opts.mode == "consensus" else "does not restart its server"
            raise ConfigError("--nemesis", f"kill-server@{e.step}: expected only in broadcast mode "
                                           f"({opts.mode} mode {why})")
        if e.target == RECORDER and not opts.record:
            raise ConfigError("--nemesis", f"kill-recorder@{e.step}: expected a recorded run, "
                                           "not one with --no-record")
    return events


def supervise(opts: RunOptions) -> dict:
    """Run the scenario over real processes; return the summary (also written to RUN_DIR)."""
    if opts.mode not in MODES:
        raise ConfigError("--mode", f"expected one of {', '.join(MODES)}, found {opts.mode!r}")
    sc = opts.scenario
    structure = structure_of(sc)  # once, before the forks: every process shares it
    structure.check_runtime(opts.mode, opts.method)
    removable = on_loss_policy(opts, structure)
    if opts.record:
        recorder_finish_base_s()  # a bad DEEPTEAMS_RECORDER_FINISH_S: its error before anything starts
    if opts.foxglove is not None and not opts.record:
        raise ConfigError("--foxglove", "the live view is served by the recorder: expected a "
                                        "recorded run, not --no-record")
    if opts.agents_per_process < 1:
        raise ConfigError("--agents-per-process",
                          f"expected an integer >= 1, found {opts.agents_per_process}")
    if opts.agents_per_process > 1 and opts.mode == "predicted" and (opts.secure or opts.certs):
        raise ConfigError("--agents-per-process", "predicted-mode groups are K identities in one session: "
                          "not with --secure (broadcast groups are batched, one identity each)")
    run = opts.run or new_run_id()
    try:  # before anything is created: the id names a folder and every key of the run
        Keys(run)
    except ProtocolError as exc:
        raise ConfigError("--run", str(exc)) from None
    topology = None
    if opts.mode == "consensus":
        if opts.consensus is None:
            raise ConfigError("--topology", "consensus mode needs a topology and rounds")
        topology = run_topology(opts.consensus, sc)
    nemesis = Nemesis(_nemesis_of(opts, sc.n, sc.T)) if opts.nemesis else None
    out = Path(opts.out) if opts.out else Path("logs") / run
    run_dir = RunDir(out)
    run_dir.claim()  # this run owns the directory (ConfigError if another live run has it)
    try:
        return _supervise(opts, sc, structure, removable, run, out, run_dir, topology, nemesis)
    finally:
        run_dir.release()


def _supervise(opts: RunOptions, sc, structure: TeamStructure, removable: bool, run: str, out: Path,
               run_dir: RunDir, topology: Topology | None, nemesis: Nemesis | None) -> dict:
    from deepteams.agents.agent import AgentOptions, run_agent
    from deepteams.broker.server import BrokerOptions, serve
    secure = opts.secure or opts.certs is not None
    t_certs = time.monotonic()
    if secure:
        endpoint = tls_endpoint(opts.listen, strict=True) if opts.listen else tls_endpoint(free_endpoint())
        batched = [(g[0], g[-1]) for g in groups(sc.n, opts.agents_per_process)] \
            if opts.agents_per_process > 1 and opts.mode == "broadcast" else []
        certs = secure_certs(opts, out, sc.n, endpoint, batched)
        connect = local_endpoint(endpoint)
    else:
        endpoint = plain_endpoint(opts.listen) if opts.listen else free_endpoint()
        certs = None
        connect = endpoint
    certs_s = time.monotonic() - t_certs
    # Every option checked: only now an earlier run's journals go (a new run in an old --out;
    # a refused command must not take the record of a killed run with it).
    run_dir.clear_state()
    templates = structure.templates(opts.method)  # the QP matrices, built once before forking
    t0 = time.time()
    t0m = time.monotonic()
    children = Children()
    interrupted: dict = {"flag": False, "signal": None}

    def on_signal(signum, _frame) -> None:
        # SIGINT (Ctrl-C), SIGTERM, SIGHUP (the terminal or ssh session closed): the run ends
        # as after Ctrl-C, its summary written, its recording closed; exit 128 + the signal.
        interrupted["flag"] = True
        interrupted["signal"] = interrupted["signal"] or signal.Signals(signum).name

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    r_fd, w_fd = os.pipe()
    failure = None
    bar = None
    recorder: list[int] = []
    faults = Faults(out, opts.restarts, run)
    faults.journal.flush()  # its start record: the pid a second run in this directory is told
    # The run's processes and how to restart them; their exits go to the fault kinds'
    # handlers (agents/fault_kinds.py).
    sup = Supervised(structure, out, faults, nemesis, children, removable, consensus=opts.mode == "consensus",
                     recorder=recorder)
    launch, launch_group = sup.launch, sup.launch_group  # agent / "agents a-b" -> its restart
    launch_server: Callable[[], int] | None = None
    launch_recorder: Callable[..., int] | None = None
    ended = False  # the server said b"E": the run is over, it holds its router for the recorder
    try:
        if opts.mode == "consensus":
            rec_endpoint = []
            peer_endpoints = consensus_endpoints(sc.n, certs)
            if opts.record:
                rec_endpoint = [free_endpoint()]
                if certs is not None:
                    rec_endpoint = [tls_endpoint(e) for e in rec_endpoint]
                launch_recorder = functools.partial(
                    fork_recorder, sc, run, opts, out, [], rec_endpoint, [r_fd, w_fd],
                    edges=topology.edges(), rounds=topology.rounds, certs=certs, peers=peer_endpoints)
                recorder.append(launch_recorder())
            launch.update(fork_consensus(sc, run, opts, topology, templates, out, children, r_fd, w_fd,
                                         rec_endpoint, structure, certs, endpoints=peer_endpoints,
                                         launch_group=launch_group))
            endpoint = "peer-to-peer"
        else:
            predicted = opts.mode == "predicted"
            broker_opts = BrokerOptions(scenario=sc, run=run, listen=[endpoint],
                                        step_timeout=opts.step_timeout,
                                        register_timeout=opts.register_timeout, period=opts.period,
                                        out=out, progress_fd=w_fd,
                                        predicted=predicted, structure=structure, certs=certs,
                                        method=opts.method, global_solver=opts.global_solver,
                                        groups=[(g[0], g[-1]) for g in groups(sc.n, opts.agents_per_process)]
                                        if opts.agents_per_process > 1 and not predicted else [],
                                        # the recorder receives through this router: it stays
                                        # open until the recorder has finished (below)
                                        hold_s=(opts.timeout + server_hold_s(sc.n)
                                                if opts.record and not predicted else 0.0))
            children.add(fork_child(lambda: serve(broker_opts), [r_fd]), "server")
            faults.started("server", next(iter(children.pids)))
            if not predicted:  # a new server resumes from the agents' registrations and states
                launch_server = functools.partial(fork_child, lambda: serve(broker_opts), [r_fd])
            wait_ready(r_fd, children, opts.register_timeout)
            if opts.record:  # subscribed before any agent speaks: nothing is missed
                launch_recorder = functools.partial(fork_recorder, sc, run, opts, out, [connect], [],
                                                    [r_fd, w_fd], certs=certs)
                recorder.append(launch_recorder())
            per = opts.agents_per_process
            for ids in (groups(sc.n, per) if per > 1 else []):  # scale studies: K agents a process
                g = [AgentOptions(scenario=sc, agent=i, run=run, connect=[connect], method=opts.method,
                                  out=out, templates=templates, mode=opts.mode, structure=structure,
                                  progress_fd=w_fd if predicted and i == 0 else None,
                                  rejoin_after=max(1.0, opts.step_timeout), certs=certs)
                     for i in ids]
                keep = [r_fd] if predicted and ids[0] == 0 else [r_fd, w_fd]
                name = f"agents {ids[0]}-{ids[-1]}"
                children.add(fork_child(lambda g=g: run_group(g), keep), name)
                if not predicted:
                    launch_group[name] = (lambda g=g: fork_child(lambda: run_group(
                        [dataclasses.replace(a, resume=True, progress_fd=None) for a in g]), [r_fd]))
            for i in (range(sc.n) if per == 1 else []):
                a_opts = AgentOptions(scenario=sc, agent=i, run=run, connect=[connect],
                                      method=opts.method, out=out, templates=templates,
                                      mode=opts.mode, structure=structure,
                                      progress_fd=w_fd if predicted and i == 0 else None,
                                      certs=certs)
                keep = [r_fd] if predicted and i == 0 else [r_fd, w_fd]
                children.add(fork_child(lambda a=a_opts: run_agent(a), keep), f"agent {i}")
                if not predicted:  # predicted mode has no server to rejoin after registration
                    launch[i] = (lambda a=a_opts: fork_child(
                        lambda: run_agent(dataclasses.replace(a, resume=True, progress_fd=None)), [r_fd]))
        sup.launch_server, sup.launch_recorder = launch_server, launch_recorder
        if launch_server is None:  # else kept open: a restarted server reports its steps on it
            os.close(w_fd)
            w_fd = -1
        t_forked = time.time()
        if recorder:
            faults.started("recorder", recorder[0])
        for i, pid in agent_pids(children).items():
            faults.started("agent", pid, int(i), write=False)
        faults.write()
        if opts.progress:
            from tqdm import tqdm

            bar = tqdm(total=sc.T, desc=f"{sc.name} n={sc.n}", unit="step", file=sys.stderr,
                       leave=False, dynamic_ncols=True)
        steps = 0
        deadline = t0m + opts.timeout
        while children.pids:
            if interrupted["flag"]:
                break
            if ended and set(children.pids.values()) == {"server"}:
                break  # every agent is gone: the recorder drains, then the server closes (below)
            ready, _, _ = select.select([r_fd], [], [], 0.02 if ended else 0.1)  # (the last exits)
            if ready:
                chunk = os.read(r_fd, 4096)
                ended = ended or b"E" in chunk
                got = chunk.count(b"s")  # b"R": a (restarted) server listens
                steps += got
                if bar is not None and got:
                    bar.update(got)
                if got:
                    faults.progressed()
            failure = reap(sup)
            if failure:
                break
            faults.poll()
            if recorder and exited(recorder[-1]):
                failure = recorder_exited(sup, run_dir)
                if failure:
                    break
            if nemesis is not None:
                targets = dict(agent_pids(children))
                for p, nm in children.pids.items():
                    if nm == "server":
                        targets["server"] = p
                if recorder:
                    targets["recorder"] = recorder[-1]
                nemesis.tick(steps, targets)
            if time.monotonic() > deadline:
                failure = f"run timed out after {opts.timeout:g} s"
                break
    finally:
        if bar is not None:
            bar.close()
        if nemesis is not None:
            nemesis.release()
        if ended:  # the recorder first, while the server holds the router its tail comes through
            children.stop_all(keep=("server",))
            stop_recorder(recorder, sc.n)
            children.stop_all()
        else:  # a failure or a stop mid-run: the server's stop and Report go to the recorder too
            children.stop_all()
            stop_recorder(recorder, sc.n)
        for sig, handler in old.items():
            signal.signal(sig, handler)
        os.close(r_fd)
        if w_fd >= 0:
            os.close(w_fd)
    status = "interrupted" if interrupted["flag"] else ("failed" if failure else "finished")
    summary = summarize(structure, out, run, opts, status, failure, t0, t_forked, endpoint)
    if interrupted["flag"]:
        summary["signal"] = interrupted["signal"]
    if summary["status"] == "finished" and any(s.startswith("stopped") for s in summary["agent_status"]):
        summary["status"] = "stopped"  # a stop message ended the run early: never "finished"
    faults.poll()
    summary["faults"] = faults.entries + hung_faults(out)
    if nemesis is not None:
        summary["nemesis"] = nemesis.log
    summary["secure"] = certs is not None
    if certs is not None:
        summary["certs"], summary["certs_s"] = str(certs), certs_s
    summary["recording"] = recording_totals(out, len(recorder)) if opts.record else None
    if opts.record and recorder:  # what recording.json held: the last recorder's whole report
        report = recording_report(out, len(recorder) - 1)
        if report:
            summary["recorder"] = report
    summary["wall_s"] = time.time() - t0
    try:
        replace_text(run_dir.summary, json.dumps(summary, indent=1))
    except OSError as exc:  # a full disk, the folder gone: the summary is still returned (--json)
        print(f"deepteams run: cannot write {run_dir.summary}: {exc.strerror or exc}", file=sys.stderr)
    return summary
