"""The three-host team of docs/deploy.md in network namespaces (tests/security/netns.py): a
cloud host C with ``deepteams broker`` and ``deepteams record``, hosts A and B with one
``deepteams agent --ids`` each, mutual TLS everywhere; helpers shared by the partition tests."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from netns import Star
from test_two_hosts import _host_certs as host_certs
from tests_agents_procs import session_members

from deepteams.agents.cli import main
from deepteams.common.runtime.journal import read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import resume_of
from deepteams.common.structures import structure_of
from deepteams.common.wire import Keys

CLI = [sys.executable, "-m", "deepteams.agents.cli"]
PORT = 7447  # each namespace has its own ports
RUN = "demo"


class Proc:
    """A ``deepteams`` command inside a namespace, in its own session, output to files (a
    pipe nobody reads could fill and block it)."""

    def __init__(self, ns: str, name: str, logs: Path, args: list[str]) -> None:
        self.name = name
        logs.mkdir(parents=True, exist_ok=True)
        self.out_path, self.err_path = logs / f"{name}.out", logs / f"{name}.err"
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(["ip", "netns", "exec", ns, *CLI, *args], stdout=out,
                                         stderr=err, start_new_session=True)

    def wait(self, timeout: float) -> int | None:
        """Its exit code, or None if it is still running after ``timeout`` s."""
        try:
            return self.proc.wait(timeout=max(timeout, 0.05))
        except subprocess.TimeoutExpired:
            return None

    def err(self, tail: int = 2000) -> str:
        return self.err_path.read_text()[-tail:]

    def out(self) -> str:
        return self.out_path.read_text()

    def close(self) -> None:
        """Kill what is left of it: our own child and its session only, by pid."""
        for pid in session_members(self.proc.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


@dataclass
class Team:
    """Server and recorder on C, ``on_a`` on A, ``on_b`` on B (certificates per host)."""

    net: Star
    root: Path
    scenario: str
    n: int
    T: int
    on_a: range
    on_b: range
    broker_args: list[str] = field(default_factory=list)
    zenoh_args: list[str] = field(default_factory=list)  # e.g. --zenoh-config FILE: every command
    procs: list[Proc] = field(default_factory=list)

    def __post_init__(self) -> None:
        certs = self.root / "certs"
        assert main(["certs", str(certs), "--n", str(self.n), "--host", self.net.link_a.cloud,
                     "--host", self.net.link_b.cloud]) == 0
        self.certs_c = host_certs(certs, self.root / "c" / "certs", ["server", "recorder"])
        self.certs_a = host_certs(certs, self.root / "a" / "certs", [f"agent-{i}" for i in self.on_a])
        self.certs_b = host_certs(certs, self.root / "b" / "certs", [f"agent-{i}" for i in self.on_b])
        self.out_c, self.out_a, self.out_b = (self.root / h / "out" for h in "cab")
        self.mcap = self.out_c / "run.mcap"
        self.logs = self.root / "logs"
        from deepteams.common.model.scenario import load

        self.sc = load(self.scenario, overrides={"team.n": self.n, "team.T": self.T})
        self.st = structure_of(self.sc)

    @property
    def common(self) -> list[str]:
        return [self.scenario, "--n", str(self.n), "--steps", str(self.T), "--run", RUN]

    def start(self, ns: str, name: str, *args: str) -> Proc:
        p = Proc(ns, name, self.logs, [*args, *self.zenoh_args])
        self.procs.append(p)
        return p

    def start_cloud(self) -> tuple[Proc, Proc]:
        c = self.net.cloud
        broker = self.start(c, "broker", "broker", *self.common, "--listen", f"tls/0.0.0.0:{PORT}",
                            "--certs", str(self.certs_c), "--out", str(self.out_c), *self.broker_args)
        recorder = self.start(c, "recorder", "record", "--run", RUN, "--connect", f"tls/127.0.0.1:{PORT}",
                              "--certs", str(self.certs_c), "--scenario", self.scenario, "--n", str(self.n),
                              "--steps", str(self.T), "--out", str(self.mcap), "--wait", "30",
                              # it ends with the run: the hosts' agents and the broker stay
                              # (serving their journals) while it is there
                              "--until-stop")
        wait_for(lambda: self.mcap.exists() or recorder.proc.poll() is not None, 60, "the recorder's file")
        assert recorder.proc.poll() is None, recorder.err()
        return broker, recorder

    def start_hosts(self) -> tuple[Proc, Proc]:
        a = self.start(self.net.a, "host-a", "agent", *self.common, "--ids", _spec(self.on_a),
                       "--connect", f"tls/{self.net.link_a.cloud}:{PORT}", "--certs", str(self.certs_a),
                       "--out", str(self.out_a), "--restarts", "3")
        b = self.start(self.net.b, "host-b", "agent", *self.common, "--ids", _spec(self.on_b),
                       "--connect", f"tls/{self.net.link_b.cloud}:{PORT}", "--certs", str(self.certs_b),
                       "--out", str(self.out_b), "--restarts", "3")
        return a, b

    def step_of(self, i: int) -> int:
        """The last step agent i reported (its journal on its host), -1 before the first."""
        out = self.out_a if i in self.on_a else self.out_b
        path = RunDir(out).agent(i)
        if not path.exists():
            return -1
        r = resume_of(read_journal(path, RUN), Keys(RUN), i, self.st.shapes, self.st.m)
        return -1 if r is None else r.step

    def agent_pid(self, i: int) -> int:
        out = self.out_a if i in self.on_a else self.out_b
        return int(json.loads((out / "pids.json").read_text())["agents"][str(i)])

    def close(self) -> None:
        for p in self.procs:
            p.close()


def _spec(ids: range) -> str:
    return f"{ids.start}-{ids.stop - 1}"


def wait_for(predicate: Callable[[], bool], timeout: float, what: str, poll: float = 0.05) -> float:
    """Until ``predicate()`` holds (bounded by ``timeout``); the time it took."""
    t0 = time.monotonic()
    deadline = t0 + timeout
    while time.monotonic() < deadline:
        if predicate():
            return time.monotonic() - t0
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
