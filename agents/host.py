"""The agents of one host: ``deepteams agent SCENARIO --ids SPEC`` (multi-machine runs).

Each host of a multi-machine run starts its share of the team with one command: the agents of
``SPEC`` (ids and ranges, ``0-9``, ``0,3,5-7``), one process each or in groups of
``--agents-per-process``, clients of the cloud server at ``--connect``. Like ``deepteams run``
on one machine it restarts a crashed agent (up to ``--restarts``, exactly: it resumes from its
journal), writes ``pids.json`` and one journal per process in ``--out`` and owns that directory
while it runs; its fault handling is the supervisor's (agents/fault_kinds.py). It exits 0 when
all its agents finished, 1 naming the first that failed for good, 128 + the signal when
interrupted.

``--mode consensus`` (with the run's consensus options, the same as every other host's and the
broker's): its agents are consensus peers (consensus/node.py), each a client of the router of
``deepteams broker --mode consensus`` at ``--connect``, through which every round goes, to a
neighbour on this host too (deepteams.broker.collector); a crashed peer is restarted from its
journal and rejoins its neighbours exactly, as under ``deepteams run --mode consensus``. When
the broker stops the run (a peer lost for good, on any host), the peers end as ``stopped`` and
this command exits 1 saying so.

>>> parse_ids("0,3,5-7", 10)
[0, 3, 5, 6, 7]
>>> parse_ids("4-2", 10)
Traceback (most recent call last):
...
deepteams.common.errors.ConfigError: --ids: 4-2: a range a-b needs a <= b
"""

from __future__ import annotations

import dataclasses
import select
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

from deepteams.agents.agent import AgentOptions, run_agent
from deepteams.agents.fault_kinds import Supervised, reap
from deepteams.agents.faults import Faults
from deepteams.agents.group import run_group
from deepteams.agents.processes import Children, agent_pids, fork_child
from deepteams.agents.topology import run_topology
from deepteams.common.errors import ConfigError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.structures import structure_of

__all__ = ["HostOptions", "parse_ids", "run_host", "consensus_peer"]


def parse_ids(spec: str, n: int) -> list[int]:
    """The agent ids of ``spec`` (comma-separated ids and ranges a-b), sorted, each in 0..n-1."""
    ids: set[int] = set()
    for item in (s.strip() for s in str(spec).split(",")):
        if not item:
            raise ConfigError("--ids", f"{spec!r}: an empty item (expected ids and ranges like 0-9,12)")
        a, dash, b = item.partition("-")
        try:
            lo, hi = int(a), int(b) if dash else int(a)
        except ValueError:
            raise ConfigError("--ids", f"{item}: expected an id or a range a-b of ids") from None
        if lo > hi:
            raise ConfigError("--ids", f"{item}: a range a-b needs a <= b")
        if lo < 0 or hi >= n:
            raise ConfigError("--ids", f"{item}: the ids of this team are 0..{n - 1}")
        ids.update(range(lo, hi + 1))
    return sorted(ids)


def _blocks(ids: list[int], per_process: int) -> list[list[int]]:
    """Consecutive ids in processes of at most ``per_process`` (a group's ids are a range)."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and runs[-1][-1] == i - 1 and len(runs[-1]) < per_process:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


@dataclass
class HostOptions:
    scenario: Scenario
    ids: list[int]
    run: str
    connect: str
    out: Path
    method: str = "decomposed"
    certs: Path | None = None
    restarts: int = 3
    agents_per_process: int = 1
    mode: str = "broadcast"  # or "predicted", or "consensus" (with ``consensus``)
    consensus: object | None = None  # deepteams.consensus.protocol.ConsensusConfig


def consensus_peer(sc: Scenario, i: int, run: str, connect: str, cfg, *, out: Path | None = None,
                   certs: Path | None = None, method: str = "decomposed", topology=None, templates=None,
                   structure=None):
    """Consensus peer i of a run across hosts, a client of the broker's router at ``connect``
    (deepteams.broker.collector): ``(resume=False) -> exit code``, to call after the fork."""
    from deepteams.consensus.node import NodeOptions, run_node

    if topology is None:
        topology = run_topology(cfg, sc)
    opts = NodeOptions(scenario=sc, agent=i, run=run, endpoints=[], topology=topology, accel=cfg.accel,
                       method=method, out=out, round_timeout=cfg.round_timeout, templates=templates,
                       structure=structure, certs=certs, router=[connect])
    return lambda resume=False: run_node(dataclasses.replace(opts, resume=resume))


def _stopped(o: HostOptions) -> list[tuple[int, str]]:
    """This host's consensus peers that ended on the broker's stop: (agent, status)."""
    from deepteams.common.runtime.views import result_of

    found = []
    for i in o.ids:
        res = result_of(o.out, i)
        status = str(res["meta"].get("status", "")) if res is not None else ""
        if status.startswith("stopped"):
            found.append((i, status))
    return found


def run_host(o: HostOptions) -> int:
    secure_unbatched = o.certs is not None and o.mode != "broadcast"
    if o.agents_per_process > 1 and (o.mode == "consensus" or secure_unbatched):
        raise ConfigError("--agents-per-process", "groups of agents run in broadcast mode (batched: one "
                                                  "identity each, group-<a>-<b>, with --certs) or in "
                                                  "predicted mode without --certs")
    if o.mode == "consensus" and o.consensus is None:
        raise ConfigError("--rounds", "consensus mode needs the run's topology and rounds")
    structure = structure_of(o.scenario)
    structure.check_runtime(o.mode, o.method)
    templates = structure.templates(o.method)  # built once, before the forks
    topology = None
    if o.mode == "consensus":  # the graph every host and the broker build alike, once
        topology = run_topology(o.consensus, o.scenario)
    run_dir = RunDir(o.out)
    run_dir.claim()
    try:
        return _host(o, structure, templates, topology)
    finally:
        run_dir.release()


def _host(o: HostOptions, structure, templates, topology) -> int:
    faults = Faults(o.out, o.restarts, o.run)
    faults.journal.flush()
    children = Children()
    # The cloud server (or the consensus router) is on another host: an agent is restarted
    # whenever its restarts allow.
    sup = Supervised(structure, o.out, faults, None, children, removable=False, remote_server=True,
                     consensus=o.mode == "consensus")
    interrupted: dict = {"signal": None}

    def on_signal(signum, _frame) -> None:
        interrupted["signal"] = interrupted["signal"] or signum

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    base = dict(scenario=o.scenario, run=o.run, connect=[o.connect], method=o.method, out=o.out,
                templates=templates, mode=o.mode, structure=structure, serve_journal=True)
    failure = None
    try:
        for i in (o.ids if o.mode == "consensus" else []):  # a peer resumes from its journal
            peer = consensus_peer(o.scenario, i, o.run, o.connect, o.consensus, out=o.out, certs=o.certs,
                                  method=o.method, topology=topology, templates=templates,
                                  structure=structure)
            children.add(fork_child(peer, []), f"agent {i}")
            sup.launch[i] = (lambda peer=peer: fork_child(lambda: peer(resume=True), []))
        for ids in (_blocks(o.ids, o.agents_per_process) if o.mode != "consensus" else []):
            if len(ids) == 1:
                a = AgentOptions(agent=ids[0], certs=o.certs, **base)
                children.add(fork_child(lambda a=a: run_agent(a), []), f"agent {ids[0]}")
                if o.mode != "predicted":  # predicted mode has no server to rejoin after registration
                    sup.launch[ids[0]] = (lambda a=a: fork_child(
                        lambda: run_agent(dataclasses.replace(a, resume=True)), []))
            else:
                g = [AgentOptions(agent=i, certs=o.certs, **base) for i in ids]
                name = f"agents {ids[0]}-{ids[-1]}"
                children.add(fork_child(lambda g=g: run_group(g), []), name)
                if o.mode != "predicted":
                    sup.launch_group[name] = (lambda g=g: fork_child(lambda: run_group(
                        [dataclasses.replace(a, resume=True) for a in g]), []))
        for i, pid in agent_pids(children).items():
            faults.started("agent", pid, int(i), write=False)
        faults.write()
        while children.pids and interrupted["signal"] is None:
            select.select([], [], [], 0.1)
            failure = reap(sup)
            if failure:
                break
            faults.poll()
    finally:
        children.stop_all()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    restarts = sum(1 for f in faults.entries if f["action"] == "restarted")
    who = f"{len(o.ids)} agent{'s' if len(o.ids) != 1 else ''} on this host"
    if interrupted["signal"] is not None:
        print(f"deepteams agent: {who}: interrupted", file=sys.stderr)
        return 128 + int(interrupted["signal"])
    if failure:
        print(f"deepteams agent: {who}: {failure}", file=sys.stderr)
        return 1
    stopped = _stopped(o) if o.mode == "consensus" else []
    if stopped:  # the broker ended the run (a peer lost for good elsewhere, say): not finished
        i, status = stopped[0]
        print(f"deepteams agent: {who}: agent {i} {status} (by the broker; {len(stopped)} stopped)",
              file=sys.stderr)
        return 1
    print(f"{who} finished ({restarts} restart{'s' if restarts != 1 else ''}); journals in {o.out / 'state'}")
    return 0
