"""Several agents in one OS process, for scale studies (``--agents-per-process K``).

K :class:`deepteams.agents.agent.Agent` objects share one Zenoh client session and one inbox.
Each keeps its own keys, messages, sequence numbers, controller, plant, liveliness token,
checkpoint and result file, so the server, the recorder, replay and analysis see exactly what K
separate processes would publish. The cloud server's parameters, deep states and stop are
subscribed once and handed to every agent of the group in turn, in agent order (each decodes
and validates them itself, as it does alone). One process per agent stays the default and the
design; grouping only saves processes, sessions and wakeups.
"""

from __future__ import annotations

import signal
import time

import zenoh

from deepteams.agents.agent import REPORT_LINGER_S, Agent, AgentOptions, _Done, _write_result
from deepteams.common.bus import Inbox, make_config, send_report
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.wire import Keys

__all__ = ["run_group", "groups"]

STOP_DRAIN_S = 0.2  # as agents/agent.py: deep states the stop may have overtaken


def groups(n: int, per_process: int) -> list[list[int]]:
    """Agent ids 0..n-1 in consecutive groups of ``per_process`` (the last may be smaller)."""
    if per_process < 1:
        raise ConfigError("--agents-per-process", f"expected an integer >= 1, found {per_process}")
    return [list(range(s, min(s + per_process, n))) for s in range(0, n, per_process)]


def _check(opts_list: list[AgentOptions]) -> None:
    if not opts_list:
        raise ConfigError("--agents-per-process", "a group needs at least one agent")
    first = opts_list[0]
    for o in opts_list:
        if (o.run, o.connect, o.mode, o.certs) != (first.run, first.connect, first.mode, first.certs):
            raise ConfigError("--agents-per-process", "the agents of a group share run, connect, "
                                                      "mode and certs")
    if first.certs is not None:
        raise ConfigError("--agents-per-process", "grouped agents share one session and so one "
                                                  "identity: not with --secure")


def run_group(opts_list: list[AgentOptions]) -> int:
    """Run the agents of ``opts_list`` in this process until the run ends.

    Exit codes as :func:`deepteams.agents.agent.run_agent`: 0 done, 3 interrupted, 1 failed
    (any agent timed out).
    """
    _check(opts_list)
    first = opts_list[0]
    keys = Keys(first.run)
    stop = {"flag": False}
    inbox = Inbox()

    def on_signal(signum, _frame) -> None:
        stop["flag"] = True
        inbox.wake()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    cpu0 = time.process_time_ns()
    code = 0
    with zenoh.open(make_config("client", connect=first.connect)) as session:
        agents = [Agent(o, session) for o in opts_list]
        live = list(agents)  # not yet done, in agent order
        subs = [inbox.subscribe(session, keys.params, "params"),
                inbox.subscribe(session, keys.deep, "deep"),
                inbox.subscribe(session, keys.ctl("stop"), "stop")]
        tokens = [session.liveliness().declare_token(keys.alive(a.i)) for a in agents]
        for a in agents:
            a.register()
        retry = first.register_retry
        next_retry = time.monotonic() + retry
        last_heard = time.monotonic()
        empty = Inbox()  # what an agent's own stop handling may drain: the group drains itself

        def deliver(tag: str, payload: bytes, key: str | None) -> None:
            for a in list(live):
                try:
                    a.handle(tag, payload, empty, key)
                except ProtocolError:
                    a.dropped += 1
                except _Done:
                    live.remove(a)

        try:
            while live:
                if stop["flag"]:
                    for a in live:
                        a.status = "interrupted"
                    code = 3
                    break
                item = inbox.get(timeout=0.25)
                now = time.monotonic()
                if item is None or item[0] == "wake":
                    if any(a.law_phase < a.phase for a in live) and now >= next_retry:
                        for a in live:
                            if a.law_phase < a.phase:
                                a.register()
                        retry = min(2.0 * retry, 8.0)
                        next_retry = now + retry
                    elif now - last_heard > first.rejoin_after and now >= next_retry:
                        for a in live:
                            if a.status == "running":
                                a.rejoin()
                        next_retry = now + first.rejoin_after
                    if now - last_heard > first.idle_timeout:
                        for a in live:
                            a.status = "timed out"
                        code = 1
                        break
                    continue
                last_heard = now
                tag, key, payload = item
                if tag == "stop":
                    # The stop may overtake the last deep state: hand what follows it first.
                    deadline = time.monotonic() + STOP_DRAIN_S
                    while any(a.status != "finished" for a in live) and time.monotonic() < deadline:
                        more = inbox.get(timeout=0.02)
                        if more is not None and more[0] == "deep":
                            deliver("deep", more[2], more[1])
                deliver(tag, payload, key)
        except Exception:
            code = 1
            raise
        finally:
            for a in agents:
                send_report(a.out, keys.report(a.i), a.i, a.k)
            time.sleep(REPORT_LINGER_S)
            for t in tokens:
                t.undeclare()
            for s in subs:
                s.undeclare()
            counters = [a.out.counters() for a in agents]
    cpu = (time.process_time_ns() - cpu0) // len(agents)  # the process's CPU, shared evenly
    for a, c in zip(agents, counters, strict=True):
        if a.ckpt is not None:
            a.ckpt.close()
        if a.opts.out is not None:
            _write_result(a.opts.out, a, a.result(c, cpu))
    return code


def run_grouped_team(sc, per_process: int, out, *, run: str = "grouped", method: str = "decomposed",
                     step_timeout: float = 60.0, register_timeout: float = 600.0,
                     timeout: float = 1200.0) -> dict:
    """A broadcast run without the supervisor: the cloud server and ceil(n / K) group processes,
    forked; waits for all (``timeout`` s at most) and returns x (T, n, d_x), u (T, n, d_u) from
    the agents' result files, the exit codes and the times (for tests and benchmarks).
    """
    import os
    import select
    from pathlib import Path

    import numpy as np

    from deepteams.broker.server import BrokerOptions, serve
    from deepteams.common.bus import free_endpoint
    from deepteams.common.structures import structure_of

    out = Path(out)
    st = structure_of(sc)
    templates = st.templates(method)
    endpoint = free_endpoint()
    r, w = os.pipe()
    t0 = time.monotonic()

    def fork(target) -> int:
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                os.close(r)
                code = target()
            finally:
                os._exit(code)
        return pid

    server = fork(lambda: serve(BrokerOptions(scenario=sc, run=run, listen=[endpoint], out=out,
                                              progress_fd=w, structure=st, step_timeout=step_timeout,
                                              register_timeout=register_timeout)))
    ready, _, _ = select.select([r], [], [], 60)
    if not ready or os.read(r, 1) != b"R":
        raise RuntimeError("the cloud server did not start listening")
    pids = [server]
    for ids in groups(sc.n, per_process):
        opts = [AgentOptions(scenario=sc, agent=i, run=run, connect=[endpoint], method=method, out=out,
                             templates=templates, structure=st, rejoin_after=step_timeout,
                             idle_timeout=register_timeout) for i in ids]
        pids.append(fork(lambda o=opts: run_group(o)))
    os.close(w)
    t_forked = time.monotonic()
    codes: dict[int, int] = {}
    deadline = t0 + timeout
    while len(codes) < len(pids) and time.monotonic() < deadline:
        for pid in pids:
            if pid not in codes:
                done, status = os.waitpid(pid, os.WNOHANG)
                if done:
                    codes[pid] = os.waitstatus_to_exitcode(status)
        time.sleep(0.05)
    for pid in pids:
        if pid not in codes:
            os.kill(pid, signal.SIGKILL)
            codes[pid] = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
    wall = time.monotonic() - t0
    os.close(r)
    x = np.full((sc.T, sc.n, sc.d_x), np.nan)
    u = np.full((sc.T, sc.n, sc.d_u), np.nan)
    for i in range(sc.n):
        f = out / "agents" / f"{i}.npz"
        if f.exists():
            with np.load(f) as z:
                x[:, i], u[:, i] = z["x"], z["u"]
    return {"x": x, "u": u, "server_code": codes[server], "group_codes": [codes[p] for p in pids[1:]],
            "wall_s": wall, "fork_s": t_forked - t0}
