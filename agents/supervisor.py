"""``deepteams run``: launch the cloud server and n agent processes, watch, summarize, clean up.

The supervisor imports everything and loads the scenario once, then forks each process before
any Zenoh session exists (a fork starts an agent in milliseconds; a fresh interpreter takes
~0.4 s). Children die with the supervisor (PR_SET_PDEATHSIG); on SIGINT/SIGTERM, or when any
child fails, every child is stopped, and none is left behind.

``secure`` (``deepteams run --secure [--certs DIR]``): every endpoint is ``tls/`` with mutual
TLS, each process holds its own role's certificate (made into RUN_DIR/certs when no DIR is
given), the server's router enforces default-deny access control per role, and in consensus
mode each peer admits neighbour j only on ``agent/<j>/**`` (deepteams.common.security). The
trajectory is the plain run's, bit for bit.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools
import json
import os
import secrets
import select
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepteams.agents.faults import Faults, Nemesis, parse_nemesis
from deepteams.agents.group import groups, run_group
from deepteams.common.bus import free_endpoint, free_endpoints
from deepteams.common.checkpoint import Checkpoint
from deepteams.common.errors import ConfigError, RunError
from deepteams.common.results import save_trajectory
from deepteams.common.scenario import Scenario
from deepteams.common.security import plain_endpoint, tls_endpoint
from deepteams.common.structures import TeamStructure, structure_of

__all__ = ["RunOptions", "supervise", "new_run_id"]

MODES = ("broadcast", "consensus", "predicted")


@dataclass
class RunOptions:
    scenario: Scenario
    mode: str = "broadcast"
    method: str = "decomposed"
    out: Path | None = None
    run: str | None = None
    listen: str | None = None
    step_timeout: float = 5.0
    register_timeout: float = 60.0
    period: float = 0.0
    progress: bool = True
    timeout: float = 600.0
    consensus: object | None = None  # deepteams.consensus.protocol.ConsensusConfig
    record: bool = True  # RUN_DIR/run.mcap by a recorder process
    foxglove: int | None = None  # serve the channels live on the Foxglove WebSocket protocol
    secure: bool = False  # mutual TLS and access control (implied by certs)
    certs: Path | None = None  # the run's certificates (deepteams certs); default RUN_DIR/certs
    restarts: int = 3  # per agent: a crashed agent is restarted this many times
    agents_per_process: int = 1  # > 1: K agents share a process and a Zenoh session (scale studies)
    nemesis: str | None = None  # faults to inject (agents/faults.py: parse_nemesis)
    extra: dict = field(default_factory=dict)


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(2)


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:  # not Linux: the supervisor's own cleanup still applies
        pass


def _fork(target: Callable[[], int], close_fds: list[int]) -> int:
    pid = os.fork()
    if pid == 0:  # child: never return into the parent's stack
        code = 1
        try:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            _die_with_parent()
            for fd in close_fds:
                with contextlib.suppress(OSError):  # closed in the parent since (a restart)
                    os.close(fd)
            code = target()
        except BaseException as exc:  # noqa: BLE001 - report anything, then exit
            print(f"deepteams child {os.getpid()}: {type(exc).__name__}: {exc}", file=sys.stderr)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    return pid


class _Children:
    def __init__(self) -> None:
        self.pids: dict[int, str] = {}
        self.codes: dict[str, int] = {}

    def add(self, pid: int, name: str) -> None:
        self.pids[pid] = name

    def reap(self) -> list[tuple[str, int]]:
        done = []
        for pid in list(self.pids):
            try:
                got, status = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                got, status = pid, 0
            if got:
                name = self.pids.pop(pid)
                code = os.waitstatus_to_exitcode(status)
                self.codes[name] = code
                done.append((name, code))
        return done

    def signal_all(self, sig: int) -> None:
        for pid in self.pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass

    def stop_all(self, grace: float = 5.0) -> None:
        self.signal_all(signal.SIGTERM)
        deadline = time.monotonic() + grace
        while self.pids and time.monotonic() < deadline:
            self.reap()
            time.sleep(0.02)
        if self.pids:
            self.signal_all(signal.SIGKILL)
            while self.pids:
                self.reap()
                time.sleep(0.01)


RECORDER_FINISH_S = 10.0


def _segment(out: Path, segment: int, suffix: str) -> Path:
    """RUN_DIR/run.mcap, then run.1.mcap, ... after recorder restarts (likewise recording.json)."""
    stem = "run" if suffix == ".mcap" else "recording"
    return out / (f"{stem}{suffix}" if segment == 0 else f"{stem}.{segment}{suffix}")


def _fork_recorder(sc: Scenario, run: str, opts: RunOptions, out: Path, connect: list[str],
                   listen: list[str], close: list[int], edges: list | None = None,
                   rounds: int | None = None, certs: Path | None = None, segment: int = 0) -> int:
    """Fork the recorder and wait until it is subscribed (it writes b"R" on its own pipe)."""
    from deepteams.broker.recording.loop import record
    from deepteams.broker.recording.recorder import RecorderOptions

    ready_r, ready_w = os.pipe()
    if opts.foxglove is not None:
        port = opts.foxglove or int(free_endpoint().rsplit(":", 1)[1])  # 0: a free port
        opts.foxglove = port
        print(f"Foxglove live view: connect to ws://127.0.0.1:{port}", file=sys.stderr)
    rec_opts = RecorderOptions(
        run=run, connect=connect, listen=listen, out=_segment(out, segment, ".mcap"), scenario_text=sc.source,
        scenario_name=sc.name, overrides={"team.n": sc.n, "team.T": sc.T},
        params={"mode": opts.mode, "method": opts.method, "run": run,
                **({"edges": [list(e) for e in edges], "rounds": rounds} if edges else {})},
        ready_fd=ready_w, report_path=_segment(out, segment, ".json"),
        mode="client" if connect else "peer", finish_timeout=RECORDER_FINISH_S, overwrite=True,
        foxglove_port=opts.foxglove,
    )
    security = None
    if certs is not None:  # a client of the server's router, or (consensus) a peer of every agent
        from deepteams.common.certs import RECORDER
        from deepteams.common.security import Security, recorder_access_control

        security = Security(certs, RECORDER, None if connect else recorder_access_control(run, sc.n))
    pid = _fork(lambda: record(rec_opts, security=security), [*close, ready_r])
    os.close(ready_w)
    try:
        ready, _, _ = select.select([ready_r], [], [], 30.0)
        if not ready or os.read(ready_r, 1) != b"R":
            raise RunError("the recorder did not subscribe within 30 s")
    finally:
        os.close(ready_r)
    return pid


def _exited(pid: int) -> bool:
    """True once the child ``pid`` has exited (reaped here)."""
    try:
        got, _ = os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return got != 0


def _recover_segment(path: Path) -> dict:
    """Rewrite a killed recorder's file as a finished one, in place; what it kept."""
    from deepteams.broker.recording.recover import recover

    if not path.exists():
        return {"file": str(path), "recovered": False}
    tmp = path.with_name(path.stem + ".recovering.mcap")
    try:
        report = recover(path, tmp)
    except Exception as exc:  # noqa: BLE001 - a fault report, not a crash of the run
        tmp.unlink(missing_ok=True)
        return {"file": str(path), "recovered": False, "error": f"{type(exc).__name__}: {exc}"}
    os.replace(tmp, path)
    return {"file": str(path), "recovered": True, "messages": getattr(report, "messages", None)}


def _stop_recorder(recorder: list[int]) -> None:
    """SIGTERM after every other process is gone: it drains the tail, then finishes the file."""
    for pid in recorder[-1:]:  # the earlier ones (restarted) are gone
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            continue
        deadline = time.monotonic() + RECORDER_FINISH_S + 5.0
        while time.monotonic() < deadline:
            got, _ = os.waitpid(pid, os.WNOHANG)
            if got:
                break
            time.sleep(0.02)
        else:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)


def _recording(out: Path, segments: int = 1) -> dict | None:
    """The recording's totals: the recorder's own report, or, when it was restarted, every
    segment read back against the senders' reports (deepteams.broker.analysis)."""
    f = _segment(out, segments - 1, ".json")
    if not f.exists():
        return {"file": str(out / "run.mcap"), "complete": False, "error": "no recorder report"}
    rep = json.loads(f.read_text())
    t = rep["totals"]
    summary = {"file": str(out / "run.mcap"), "complete": rep["complete"], "written": t["written"],
               "published": t["published"], "missing": t["missing"], "malformed": t["malformed"],
               "unreported": t["unreported"], "senders_unreported": rep["senders_unreported"]}
    if segments > 1:
        from deepteams.broker.analysis import analyze

        res = analyze(out)
        summary.update(segments=[str(_segment(out, k, ".mcap")) for k in range(segments)],
                       written=res["messages"], published=sum(res["published"].values()),
                       missing=res["missing"], malformed=res["malformed"])
        summary["complete"] = bool(rep["complete"] and res["missing"] == 0 and res["malformed"] == 0)
    return summary


def _fork_consensus(sc, run, opts, topology, templates, out, children, r_fd, w_fd,
                    extra_connect: list[str], structure, certs: Path | None = None) -> dict:
    from deepteams.consensus.node import NodeOptions, run_node

    endpoints = free_endpoints(sc.n)
    if certs is not None:
        endpoints = [tls_endpoint(e) for e in endpoints]
    cfg = opts.consensus
    launch: dict[int, Callable[[], int]] = {}
    for i in range(sc.n):
        n_opts = NodeOptions(scenario=sc, agent=i, run=run, endpoints=endpoints, topology=topology,
                             accel=cfg.accel, method=opts.method, out=out,
                             round_timeout=cfg.round_timeout, templates=templates, structure=structure,
                             progress_fd=w_fd if i == 0 else None,
                             extra_connect=extra_connect, certs=certs)
        keep = [r_fd] if i == 0 else [r_fd, w_fd]
        children.add(_fork(lambda a=n_opts: run_node(a), keep), f"agent {i}")
        launch[i] = (lambda a=n_opts: _fork(
            lambda: run_node(dataclasses.replace(a, resume=True, progress_fd=None)), [r_fd]))
    return launch


def _wait_ready(fd: int, children: _Children, timeout: float) -> None:
    """Block until the cloud server listens (it writes b"R"), so agents connect at once."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready and os.read(fd, 1) == b"R":
            return
        for name, code in children.reap():
            raise RunError(f"{name} exited with code {code} before listening")
    raise RunError(f"the cloud server did not start listening within {timeout:g} s")


def _secure_certs(opts: RunOptions, out: Path, n: int, endpoint: str) -> Path:
    """The run's certificates: ``opts.certs`` checked, else RUN_DIR/certs (made if absent)."""
    from deepteams.common.certs import RECORDER, SERVER, agent_role, generate
    from deepteams.common.security import check_certs

    roles = [SERVER, RECORDER, *(agent_role(i) for i in range(n))]
    if opts.certs is not None:
        if not Path(opts.certs).is_dir():
            raise ConfigError("--certs", f"{opts.certs} is not a directory of certificates "
                                         f"(make one with 'deepteams certs DIR --n {n}')")
        for role in roles:
            check_certs(opts.certs, role)
        return Path(opts.certs)
    certs = out / "certs"
    if certs.is_dir() and any(certs.iterdir()):
        for role in roles:  # a RUN_DIR used before: its certificates, if complete
            check_certs(certs, role)
        return certs
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    extra = [host] if host and host not in ("0.0.0.0", "::", "localhost", "127.0.0.1") else []
    generate(certs, n, extra)
    return certs


def _local(endpoint: str) -> str:
    """Where this machine's processes connect to a listener on ``endpoint`` (0.0.0.0: loopback,
    whose name the certificates carry)."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    return f"{proto}/127.0.0.1:{port}" if host in ("0.0.0.0", "[::]") else endpoint


def supervise(opts: RunOptions) -> dict:
    """Run the scenario over real processes; return the summary (also written to RUN_DIR)."""
    from deepteams.agents.agent import AgentOptions, run_agent
    from deepteams.broker.server import BrokerOptions, serve
    if opts.mode not in MODES:
        raise ConfigError("--mode", f"expected one of {', '.join(MODES)}, found {opts.mode!r}")
    sc = opts.scenario
    structure = structure_of(sc)  # once, before the forks: every process shares it
    structure.check_runtime(opts.mode, opts.method)
    if opts.agents_per_process < 1:
        raise ConfigError("--agents-per-process",
                          f"expected an integer >= 1, found {opts.agents_per_process}")
    if opts.agents_per_process > 1 and (opts.mode == "consensus" or opts.secure or opts.certs):
        raise ConfigError("--agents-per-process", "groups of agents run in broadcast or predicted mode "
                          "without --secure (one process holds one identity and one session)")
    run = opts.run or new_run_id()
    out = Path(opts.out) if opts.out else Path("logs") / run
    out.mkdir(parents=True, exist_ok=True)
    for pattern in ("*.npz", "*.ckpt", "*.npy"):
        for old in (out / "agents").glob(pattern) if (out / "agents").exists() else []:
            old.unlink()
    (out / "broker.json").unlink(missing_ok=True)
    secure = opts.secure or opts.certs is not None
    t_certs = time.monotonic()
    if secure:
        endpoint = tls_endpoint(opts.listen, strict=True) if opts.listen else tls_endpoint(free_endpoint())
        certs = _secure_certs(opts, out, sc.n, endpoint)
        connect = _local(endpoint)
    else:
        endpoint = plain_endpoint(opts.listen) if opts.listen else free_endpoint()
        certs = None
        connect = endpoint
    certs_s = time.monotonic() - t_certs
    templates = structure.templates(opts.method)  # the QP matrices, built once before forking
    t0 = time.time()
    t0m = time.monotonic()
    children = _Children()
    interrupted = {"flag": False}

    def on_signal(signum, _frame) -> None:
        interrupted["flag"] = True

    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    topology = None
    if opts.mode == "consensus":
        from deepteams.consensus.protocol import build_topology

        if opts.consensus is None:
            raise ConfigError("--topology", "consensus mode needs a topology and rounds")
        topology = build_topology(opts.consensus, sc.n, sc.x0, seed=sc.seed)
    r_fd, w_fd = os.pipe()
    failure = None
    bar = None
    recorder: list[int] = []
    faults = Faults(out, opts.restarts)
    nemesis = Nemesis(parse_nemesis(opts.nemesis, sc.n, sc.T)) if opts.nemesis else None
    launch: dict[int, Callable[[], int]] = {}  # agent -> how to restart it
    launch_server: Callable[[], int] | None = None
    launch_recorder: Callable[..., int] | None = None
    launch_group: dict[str, Callable[[], int]] = {}  # "agents a-b" -> how to restart that group
    try:
        if opts.mode == "consensus":
            rec_endpoint = []
            if opts.record:
                rec_endpoint = [free_endpoint()]
                if certs is not None:
                    rec_endpoint = [tls_endpoint(e) for e in rec_endpoint]
                launch_recorder = functools.partial(
                    _fork_recorder, sc, run, opts, out, [], rec_endpoint, [r_fd, w_fd],
                    edges=topology.edges(), rounds=topology.rounds, certs=certs)
                recorder.append(launch_recorder())
            launch = _fork_consensus(sc, run, opts, topology, templates, out, children, r_fd, w_fd,
                                     rec_endpoint, structure, certs)
            endpoint = "peer-to-peer"
        else:
            predicted = opts.mode == "predicted"
            broker_opts = BrokerOptions(scenario=sc, run=run, listen=[endpoint],
                                        step_timeout=opts.step_timeout,
                                        register_timeout=opts.register_timeout, period=opts.period,
                                        out=out, progress_fd=w_fd,
                                        predicted=predicted, structure=structure, certs=certs)
            children.add(_fork(lambda: serve(broker_opts), [r_fd]), "broker")
            faults.started("server", next(iter(children.pids)))
            if not predicted:  # a new server resumes from the agents' registrations and states
                launch_server = functools.partial(_fork, lambda: serve(broker_opts), [r_fd])
            _wait_ready(r_fd, children, opts.register_timeout)
            if opts.record:  # subscribed before any agent speaks: nothing is missed
                launch_recorder = functools.partial(_fork_recorder, sc, run, opts, out, [connect], [],
                                                    [r_fd, w_fd], certs=certs)
                recorder.append(launch_recorder())
            per = opts.agents_per_process
            for ids in (groups(sc.n, per) if per > 1 else []):  # scale studies: K agents a process
                g = [AgentOptions(scenario=sc, agent=i, run=run, connect=[connect], method=opts.method,
                                  out=out, templates=templates, mode=opts.mode, structure=structure,
                                  progress_fd=w_fd if predicted and i == 0 else None,
                                  rejoin_after=max(1.0, opts.step_timeout), stop_drain_s=0.0)
                     for i in ids]
                keep = [r_fd] if predicted and ids[0] == 0 else [r_fd, w_fd]
                name = f"agents {ids[0]}-{ids[-1]}"
                children.add(_fork(lambda g=g: run_group(g), keep), name)
                if not predicted:
                    launch_group[name] = (lambda g=g: _fork(lambda: run_group(
                        [dataclasses.replace(a, resume=True, progress_fd=None) for a in g]), [r_fd]))
            for i in (range(sc.n) if per == 1 else []):
                a_opts = AgentOptions(scenario=sc, agent=i, run=run, connect=[connect],
                                      method=opts.method, out=out, templates=templates,
                                      mode=opts.mode, structure=structure,
                                      progress_fd=w_fd if predicted and i == 0 else None,
                                      certs=certs)
                keep = [r_fd] if predicted and i == 0 else [r_fd, w_fd]
                children.add(_fork(lambda a=a_opts: run_agent(a), keep), f"agent {i}")
                if not predicted:  # predicted mode has no server to rejoin after registration
                    launch[i] = (lambda a=a_opts: _fork(
                        lambda: run_agent(dataclasses.replace(a, resume=True, progress_fd=None)), [r_fd]))
        if launch_server is None:  # else kept open: a restarted server reports its steps on it
            os.close(w_fd)
            w_fd = -1
        t_forked = time.time()
        if recorder:
            faults.started("recorder", recorder[0])
        for i, pid in _agent_pids(children).items():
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
            ready, _, _ = select.select([r_fd], [], [], 0.1)
            if ready:
                chunk = os.read(r_fd, 4096)
                got = chunk.count(b"s")  # b"R": a (restarted) server listens
                steps += got
                if bar is not None and got:
                    bar.update(got)
                if got:
                    faults.progressed()
            for name, code in children.reap():
                if code in (0,) or failure is not None:
                    continue
                if name == "broker" and launch_server is not None and faults.may_restart(-1):
                    killed = nemesis.killed_at.pop(-1, None) if nemesis is not None else None
                    faults.server_died(code, killed)
                    pid = launch_server()
                    children.add(pid, name)
                    faults.started("server", pid)
                    continue
                if name in launch_group and faults.may_restart(_first(name)):
                    first = _first(name)
                    killed = None
                    if nemesis is not None:
                        killed = min((nemesis.killed_at.pop(j) for j in _ids(name) if j in nemesis.killed_at),
                                     default=None)
                    faults.agent_died(first, code, _last_step(structure, out, first), killed, "restarted")
                    faults.entries[-1]["who"] = name
                    pid = launch_group[name]()
                    children.add(pid, name)
                    for j in _ids(name):
                        faults.started("agent", pid, j, write=False)
                    faults.write()
                    continue
                i = int(name.split()[1]) if name.startswith("agent ") else None
                server_up = opts.mode == "consensus" or "broker" in children.pids.values()
                if i is not None and i in launch and faults.may_restart(i) and server_up:
                    killed = nemesis.killed_at.pop(i, None) if nemesis is not None else None
                    faults.agent_died(i, code, _last_step(structure, out, i), killed, "restarted")
                    pid = launch[i]()
                    children.add(pid, name)
                    faults.started("agent", pid, i)
                else:
                    failure = f"{name} exited with code {code}"
            if failure:
                break
            faults.poll()
            if recorder and launch_recorder is not None and _exited(recorder[-1]) \
                    and faults.may_restart(-2):
                killed = nemesis.killed_at.pop(-2, None) if nemesis is not None else None
                segment = len(recorder)
                faults.recorder_died(killed, _recover_segment(_segment(out, segment - 1, ".mcap")))
                recorder.append(launch_recorder(segment=segment))
                faults.recorder_ready()  # it has subscribed: nothing published from now on is missed
                faults.started("recorder", recorder[-1])
            if nemesis is not None:
                targets = dict(_agent_pids(children))
                for p, nm in children.pids.items():
                    if nm == "broker":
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
        children.stop_all()
        _stop_recorder(recorder)
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        os.close(r_fd)
        if w_fd >= 0:
            os.close(w_fd)
    status = "interrupted" if interrupted["flag"] else ("failed" if failure else "finished")
    summary = _summarize(structure, out, run, opts, status, failure, t0, t_forked, endpoint)
    if summary["status"] == "finished" and any(s.startswith("stopped") for s in summary["agent_status"]):
        summary["status"] = "stopped"  # a stop message ended the run early: never "finished"
    faults.poll()
    summary["faults"] = faults.entries + _hung(out)
    if nemesis is not None:
        summary["nemesis"] = nemesis.log
    summary["secure"] = certs is not None
    if certs is not None:
        summary["certs"], summary["certs_s"] = str(certs), certs_s
    summary["recording"] = _recording(out, len(recorder)) if opts.record else None
    summary["wall_s"] = time.time() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _ids(name: str) -> list[int]:
    """The agent ids of a child's name: "agent 3" or "agents 0-499" (a group)."""
    tag = name.split()[1]
    a, _, b = tag.partition("-")
    return list(range(int(a), int(b or a) + 1))


def _first(name: str) -> int:
    return _ids(name)[0]


def _agent_pids(children: _Children) -> dict[str, int]:
    """Agent id (as a string) -> the pid of the process that runs it."""
    return {str(i): pid for pid, nm in children.pids.items() if nm.startswith("agent") for i in _ids(nm)}


def _last_step(structure: TeamStructure, out: Path, i: int) -> int:
    """The last step agent i reported (its checkpoint), -1 before its first report."""
    sc = structure.sc
    r = Checkpoint(out / "agents" / f"{i}.ckpt", sc.d_x, sc.d_u, structure.m).read()
    return -1 if r is None else r.step


def _hung(out: Path) -> list[dict]:
    """The server's straggler events as faults: an agent that did not report in time."""
    f = out / "broker.json"
    if not f.exists():
        return []
    events = json.loads(f.read_text()).get("events", [])
    return [{"kind": "agent late", "who": f"agent {e['agent']}", "step": e["step"],
             "detected_after_s": None, "recovered_after_s": None, "action": e["text"]}
            for e in events if e["kind"] == "straggled"]


def _summarize(structure: TeamStructure, out: Path, run: str, opts: RunOptions, status: str,
               failure: str | None, t0: float, t_forked: float, endpoint: str) -> dict:
    sc = structure.sc
    x = np.full((sc.T, sc.n, sc.d_x), np.nan)
    u = np.zeros((sc.T, sc.n, sc.d_u))
    messages = bytes_ = 0
    solve_ns = msg_ns = cpu_ns = 0
    agent_steps = 0
    max_slack = 0.0
    missing = []
    statuses: dict[str, int] = {}
    xhat = np.full((sc.T, sc.n, sc.d_x), np.nan)
    registered, finished, late = [], [], 0
    for i in range(sc.n):
        f = out / "agents" / f"{i}.npz"
        if not f.exists():
            missing.append(i)
            continue
        with np.load(f) as z:
            x[:, i], u[:, i] = z["x"], z["u"]
            if "xhat" in z.files:
                xhat[:, i] = z["xhat"]
            meta = json.loads(str(z["meta"]))
        if meta.get("registered_at"):
            registered.append(meta["registered_at"])
        finished.append(meta.get("finished_at", 0.0))
        late += meta.get("late", 0)
        messages += meta["messages"]
        bytes_ += meta["bytes"]
        solve_ns += meta["solve_ns"]
        msg_ns += meta["msg_ns"]
        cpu_ns += meta["cpu_ns"]
        agent_steps += meta["steps"]
        max_slack = max(max_slack, meta["max_slack"])
        statuses[meta["status"]] = statuses.get(meta["status"], 0) + 1
    broker = {}
    bf = out / "broker.json"
    if bf.exists():
        broker = json.loads(bf.read_text())
        messages += broker.get("messages", 0)
        bytes_ += broker.get("bytes", 0)
    complete = not missing and np.isfinite(x).all()
    xbar = structure.deep_series(x)
    stepping = broker.get("stepping_s")
    if opts.mode in ("consensus", "predicted") and finished:
        start = max(registered) if registered else broker.get("registered_at")
        stepping = (max(finished) - start) if start else None
        if registered:
            broker.setdefault("registered_at", max(registered))
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(xhat - xbar[:, None, :], axis=2)
    deep_error = float(np.nanmax(err)) if np.isfinite(err).any() else None
    summary = {
        "scenario": sc.name, "run": run, "mode": opts.mode, "method": opts.method,
        "status": status, "interrupted": status == "interrupted", "n": sc.n, "T": sc.T,
        "cost": structure.cost(x, u) if complete else None,
        "max_violation": structure.violation(x, u) if complete else None,
        "max_slack": max_slack,
        "wall_s": None,
        "steps_per_s": (sc.T / stepping) if stepping else None,
        "launch_s": (broker["registered_at"] - t0) if "registered_at" in broker else None,
        "fork_s": t_forked - t0,
        "messages": messages, "bytes": bytes_,
        "stragglers": broker.get("stragglers", 0) + late, "dropped": broker.get("dropped", 0),
        "deep_error": deep_error,
        "agents_reporting": sc.n - len(missing), "agent_status": statuses,
        "cpu_per_agent_step_us": {
            "solve": solve_ns / 1e3 / max(agent_steps, 1),
            "messaging": msg_ns / 1e3 / max(agent_steps, 1),
            "overhead": (cpu_ns - solve_ns - msg_ns) / 1e3 / max(agent_steps, 1),
        },
        "endpoint": endpoint, "run_dir": str(out),
    }
    if failure:
        summary["error"] = failure
    if "error" in broker:
        summary["error"] = broker["error"]
    save_trajectory(out / "trajectory.npz", x, u, xbar, sc.s, sc.attacked_agents, summary)
    if np.isfinite(xhat).any():
        np.save(out / "xhat.npy", xhat)
    return summary
