"""The processes of a supervised run: options, forks, the child table, recorder and consensus launch.

What ``deepteams run`` (agents/supervisor.py) starts and how: every child is a fork of the
preloaded parent, opened no Zenoh session before the fork, and dies with the supervisor
(PR_SET_PDEATHSIG). The recorder writes run.mcap, then run.1.mcap, ... after restarts.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
import os
import secrets
import select
import signal
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from deepteams.common.errors import ConfigError, RunError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.bus import free_endpoint, free_endpoints
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import lost_with_killed, report_of
from deepteams.common.security import tls_endpoint
from deepteams.common.wire import message_id

__all__ = ["MODES", "RunOptions", "new_run_id", "fork_child", "Children", "segment_path", "fork_recorder",
           "exited", "recover_segment", "stop_recorder", "recording_totals", "fork_consensus", "wait_ready",
           "secure_certs", "local_endpoint", "consensus_endpoints", "ids_of", "first_id", "agent_pids",
           "SERVER_HOLD_S", "server_hold_s", "recorder_finish_s", "recorder_kill_s",
           "RECORDER_FINISH_ENV", "recorder_finish_base_s"]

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
    global_solver: str = "server"  # broadcast: who solves the global problem ("agents": each of them)
    extra: dict = field(default_factory=dict)


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(2)


def _load_prctl() -> Callable[..., int] | None:
    try:
        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except OSError:  # not Linux: the supervisor's own cleanup still applies
        return None


# Loaded once, before any fork: loading it in each child cost ~0.6 ms of CPU there (1000
# agents: 0.6 s of a launch that is CPU-bound).
_PRCTL = _load_prctl()


def die_with_parent(parent: int) -> None:
    """SIGTERM this process when ``parent`` (the pid that forked it) dies, and exit now if it
    died already: before the request, its death sends nothing."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


def fork_child(target: Callable[[], int], close_fds: list[int]) -> int:
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # child: never return into the parent's stack
        code = 1
        try:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            # A closed terminal hangs up the whole process group: the supervisor ends the run
            # in order (a SIGTERM each, the recorder last), so its children do not die of it.
            signal.signal(signal.SIGHUP, signal.SIG_IGN)
            die_with_parent(parent)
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


class Children:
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

    def signal_all(self, sig: int, keep: tuple[str, ...] = ()) -> None:
        for pid, name in self.pids.items():
            if name in keep:
                continue
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass

    def stop_all(self, grace: float = 5.0, keep: tuple[str, ...] = ()) -> None:
        """SIGTERM every child but those named in ``keep``, SIGKILL what is left after ``grace``."""
        def left() -> bool:
            return any(name not in keep for name in self.pids.values())

        self.signal_all(signal.SIGTERM, keep)
        deadline = time.monotonic() + grace
        while left() and time.monotonic() < deadline:
            self.reap()
            time.sleep(0.02)
        if left():
            self.signal_all(signal.SIGKILL, keep)
            while left():
                self.reap()
                time.sleep(0.01)


RECORDER_FINISH_S = 10.0
RECORDER_FINISH_PER_AGENT_S = 0.005
"""The recorder's drain after its SIGTERM: at most RECORDER_FINISH_S plus this per agent (it
ends as soon as everything reported is in, so the bound only matters for a recorder behind).
n = 4000 in groups of 500 on 2 cores: its backlog took 18 s to drain; with a fixed 10 s it was
killed 5 s later and the run had no recording report."""


RECORDER_FINISH_ENV = "DEEPTEAMS_RECORDER_FINISH_S"
"""Environment variable: seconds instead of :data:`RECORDER_FINISH_S` (a number > 0). A recording
that cannot complete (fault studies and tests with ``DEEPTEAMS_PUBLISHER_CACHE=0`` and
``DEEPTEAMS_RECORDER_JOURNALS=0``: what a crash loses without them) waits out the whole bound."""


def recorder_finish_base_s() -> float:
    """:data:`RECORDER_FINISH_S`, or :data:`RECORDER_FINISH_ENV`'s value; ConfigError naming the
    variable if that is not a number of seconds > 0."""
    value = os.environ.get(RECORDER_FINISH_ENV, "").strip()
    if not value:
        return RECORDER_FINISH_S
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not (math.isfinite(seconds) and seconds > 0):
        raise ConfigError(RECORDER_FINISH_ENV, f"expected a number of seconds > 0, found {value!r}")
    return seconds


def recorder_finish_s(n: int) -> float:
    """How long the recorder of an n-agent run may drain after its SIGTERM."""
    return recorder_finish_base_s() + RECORDER_FINISH_PER_AGENT_S * n


def recorder_kill_s(n: int) -> float:
    """When stop_recorder gives up on it: its drain, then writing the file's end and its report."""
    return recorder_finish_s(n) + 5.0 + 0.001 * n


SERVER_HOLD_S = 15.0
"""How long after the run's ``--timeout`` and the recorder's stop (:func:`recorder_kill_s`) the
cloud server may still hold its router open for the recorder (broker/server.py ``Broker.hold``;
:func:`server_hold_s`). The supervisor waits for the agents to exit (bounded by that timeout),
stops the recorder (which drains for at most :func:`recorder_finish_s`), then the server; the
bound only ends a server whose supervisor cannot (its parent-death signal does that too). At
n = 1000 on 2 busy cores the agents' exits took more than 30 s after the last step."""


def server_hold_s(n: int) -> float:
    """The cloud server's hold after the run's ``--timeout`` for an n-agent run."""
    return recorder_kill_s(n) + SERVER_HOLD_S


def segment_path(out: Path, segment: int) -> Path:
    """RUN_DIR/run.mcap, then run.1.mcap, ... after recorder restarts."""
    return RunDir(out).segment(segment)


def fork_recorder(sc: Scenario, run: str, opts: RunOptions, out: Path, connect: list[str],
                   listen: list[str], close: list[int], edges: list | None = None,
                   rounds: int | None = None, certs: Path | None = None, segment: int = 0,
                   peers: list[str] | None = None) -> int:
    """Fork the recorder and wait until it is subscribed (it writes b"R" on its own pipe).

    ``peers`` (consensus mode): the agents' endpoints, which a restarted recorder (segment > 0)
    connects to itself: the peers connected to the first one and do not reconnect."""
    from deepteams.broker.recording.loop import record
    from deepteams.broker.recording.opening import RecorderOptions

    ready_r, ready_w = os.pipe()
    if opts.foxglove is not None:
        port = opts.foxglove or int(free_endpoint().rsplit(":", 1)[1])  # 0: a free port
        opts.foxglove = port
        print(f"Foxglove live view: connect to ws://127.0.0.1:{port}", file=sys.stderr)
    peer_links = list(peers or []) if segment > 0 and not connect else []
    rec_opts = RecorderOptions(
        run=run, connect=connect or peer_links, listen=listen, out=segment_path(out, segment),
        scenario_text=sc.source,
        scenario_name=sc.name, overrides={"team.n": sc.n, "team.T": sc.T},
        params={"mode": opts.mode, "method": opts.method, "global_solver": opts.global_solver, "run": run,
                **({"edges": [list(e) for e in edges], "rounds": rounds} if edges else {})},
        ready_fd=ready_w, state=RunDir(out).recorder, segment=segment,
        mode="client" if connect else "peer", finish_timeout=recorder_finish_s(sc.n), overwrite=True,
        foxglove_port=opts.foxglove,
    )
    security = None
    if certs is not None:  # a client of the server's router, or (consensus) a peer of every agent
        from deepteams.common.security import Security, recorder_access_control
        from deepteams.common.security.certs import RECORDER

        security = Security(certs, RECORDER, None if connect else recorder_access_control(run, sc.n))
    pid = fork_child(lambda: record(rec_opts, security=security), [*close, ready_r])
    os.close(ready_w)
    try:
        ready, _, _ = select.select([ready_r], [], [], 30.0)
        if not ready or os.read(ready_r, 1) != b"R":
            raise RunError("the recorder did not subscribe within 30 s")
    finally:
        os.close(ready_r)
    return pid


def exited(pid: int) -> bool:
    """True once the child ``pid`` has exited (reaped here)."""
    try:
        got, _ = os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return got != 0


def recover_segment(path: Path) -> dict:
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


def stop_recorder(recorder: list[int], n: int) -> None:
    """SIGTERM once every agent is gone (in broadcast mode while the cloud server still holds
    the router it receives through open): it drains the tail, then finishes the file (an
    n-agent run's recorder is killed after :func:`recorder_kill_s`)."""
    for pid in recorder[-1:]:  # the earlier ones (restarted) are gone
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            continue
        deadline = time.monotonic() + recorder_kill_s(n)
        while time.monotonic() < deadline:
            got, _ = os.waitpid(pid, os.WNOHANG)
            if got:
                break
            time.sleep(0.02)
        else:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)


def recording_totals(out: Path, segments: int = 1) -> dict | None:
    """The recording's totals: the recorder's own report, or, when it was restarted, every
    segment read back against the senders' reports (deepteams.broker.analysis)."""
    rep = report_of(RunDir(out).recorder, f"report/{segments - 1}")
    if not rep:
        return {"file": str(out / "run.mcap"), "complete": False, "error": "no recorder report"}
    t = rep["totals"]
    summary = {"file": str(out / "run.mcap"), "complete": rep["complete"], "written": t["written"],
               "published": t["published"], "missing": t["missing"], "malformed": t["malformed"],
               "unreported": t["unreported"], "senders_unreported": rep["senders_unreported"]}
    if "router_connected" in rep:  # False: the router closed before the recorder had drained
        summary["router_connected"] = rep["router_connected"]
    if segments > 1:
        from deepteams.broker.analysis import analyze

        res = analyze(out)
        summary.update(segments=[str(segment_path(out, k)) for k in range(segments)],
                       written=res["messages"], published=sum(res["published"].values()),
                       missing=res["missing"], malformed=res["malformed"])
        summary["lost_with_killed_senders"] = res["lost_with_killed_senders"]  # already apart
        summary["complete"] = bool(res["missing"] == 0 and res["malformed"] == 0
                                   and not summary["unreported"] and not summary["senders_unreported"])
        return summary
    summary["lost_with_killed_senders"] = 0
    if summary["missing"]:
        # A killed sender's last message may never have left it (Zenoh's send queue dies with
        # the process): not a loss of the network or the recorder, and counted apart.
        lost = lost_with_killed(out, _recorded_seqs(out))
        summary["lost_with_killed_senders"] = lost
        summary["missing"] = max(summary["missing"] - lost, 0)
        if summary["missing"] == 0 and summary["malformed"] == 0 and summary["unreported"] == 0 \
                and not summary["senders_unreported"]:
            summary["complete"] = True
    return summary


def _recorded_seqs(out: Path) -> dict[str, set[int]]:
    """Key -> the sequence numbers in the recording (every segment)."""
    from deepteams.broker.replay import iter_raw

    seqs: dict[str, set[int]] = defaultdict(set)
    for s in iter_raw(out):
        if s.payload is None:
            continue
        with contextlib.suppress(Exception):  # a malformed sample is counted elsewhere
            mid = message_id(s.payload)
            if mid is not None:
                seqs[s.key].add(mid[0])
    return seqs


def consensus_endpoints(n: int, certs: Path | None = None) -> list[str]:
    """One free loopback endpoint per consensus peer (``tls/`` with certificates)."""
    endpoints = free_endpoints(n)
    return [tls_endpoint(e) for e in endpoints] if certs is not None else endpoints


def fork_consensus(sc, run, opts, topology, templates, out, children, r_fd, w_fd,
                    extra_connect: list[str], structure, certs: Path | None = None,
                    endpoints: list[str] | None = None,
                    launch_group: dict | None = None) -> dict:
    """Fork the consensus peers, one process each or, with ``opts.agents_per_process`` K > 1, K
    per process (consensus.node.run_nodes: a thread, a session and a journal each); returns each
    single peer's restart, and puts each group's in ``launch_group`` ("agents a-b")."""
    from deepteams.agents.group import groups
    from deepteams.consensus.node import NodeOptions, run_node, run_nodes

    if endpoints is None:
        endpoints = consensus_endpoints(sc.n, certs)
    cfg = opts.consensus
    launch: dict[int, Callable[[], int]] = {}
    per = max(opts.agents_per_process, 1)
    for ids in groups(sc.n, per):
        g = [NodeOptions(scenario=sc, agent=i, run=run, endpoints=endpoints, topology=topology,
                         accel=cfg.accel, method=opts.method, out=out,
                         round_timeout=cfg.round_timeout, templates=templates, structure=structure,
                         progress_fd=w_fd if i == 0 else None,
                         extra_connect=extra_connect, certs=certs) for i in ids]
        keep = [r_fd] if ids[0] == 0 else [r_fd, w_fd]
        if len(ids) == 1 and per == 1:
            children.add(fork_child(lambda a=g[0]: run_node(a), keep), f"agent {ids[0]}")
            launch[ids[0]] = (lambda a=g[0]: fork_child(
                lambda: run_node(dataclasses.replace(a, resume=True, progress_fd=None)), [r_fd]))
            continue
        name = f"agents {ids[0]}-{ids[-1]}"
        children.add(fork_child(lambda g=g: run_nodes(g), keep), name)
        if launch_group is not None:
            launch_group[name] = (lambda g=g: fork_child(lambda: run_nodes(
                [dataclasses.replace(a, resume=True, progress_fd=None) for a in g]), [r_fd]))
    return launch


def wait_ready(fd: int, children: Children, timeout: float) -> None:
    """Block until the cloud server listens (it writes b"R"), so agents connect at once."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready and os.read(fd, 1) == b"R":
            return
        for name, code in children.reap():
            raise RunError(f"{name} exited with code {code} before listening")
    raise RunError(f"the cloud server did not start listening within {timeout:g} s")


def secure_certs(opts: RunOptions, out: Path, n: int, endpoint: str,
                 groups: list[tuple[int, int]] | None = None) -> Path:
    """The run's certificates: ``opts.certs`` checked, else RUN_DIR/certs (made if absent);
    ``groups``: the batched groups (a, b), one identity each."""
    from deepteams.common.security import check_certs
    from deepteams.common.security.certs import generate, roles

    groups = groups or []
    roles = roles(n, groups)
    if opts.certs is not None:
        if not Path(opts.certs).is_dir():
            more = f" --agents-per-process {opts.agents_per_process}" if groups else ""
            raise ConfigError("--certs", f"{opts.certs} is not a directory of certificates "
                                         f"(make one with 'deepteams certs DIR --n {n}{more}')")
        for role in roles:
            check_certs(opts.certs, role)
        return Path(opts.certs)
    certs = RunDir(out).certs
    if certs.is_dir() and any(certs.iterdir()):
        for role in roles:  # a RUN_DIR used before: its certificates, if complete
            check_certs(certs, role)
        return certs
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    extra = [host] if host and host not in ("0.0.0.0", "::", "localhost", "127.0.0.1") else []
    generate(certs, n, extra, groups=groups)
    return certs


def local_endpoint(endpoint: str) -> str:
    """Where this machine's processes connect to a listener on ``endpoint`` (0.0.0.0: loopback,
    whose name the certificates carry)."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    return f"{proto}/127.0.0.1:{port}" if host in ("0.0.0.0", "[::]") else endpoint


def ids_of(name: str) -> list[int]:
    """The agent ids of a child's name: "agent 3" or "agents 0-499" (a group)."""
    tag = name.split()[1]
    a, _, b = tag.partition("-")
    return list(range(int(a), int(b or a) + 1))


def first_id(name: str) -> int:
    return ids_of(name)[0]


def agent_pids(children: Children) -> dict[str, int]:
    """Agent id (as a string) -> the pid of the process that runs it."""
    return {str(i): pid for pid, nm in children.pids.items() if nm.startswith("agent") for i in ids_of(nm)}

