"""Several agents in one OS process (``--agents-per-process K``).

In broadcast mode a group is batched (agents/batch.py): its agents step together and publish
one message per step. In consensus and predicted modes (below) a group is K agents side by side:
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

from deepteams.agents.agent import AgentOptions, run_agents
from deepteams.agents.batch import batched, run_batched
from deepteams.common.errors import ConfigError
from deepteams.common.runtime.views import results_of

__all__ = ["run_group", "groups"]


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
    if first.certs is not None and not batched(first):
        raise ConfigError("--agents-per-process", "unbatched groups (consensus and predicted modes) share "
                                                  "one session for K identities: not with --secure")


def run_group(opts_list: list[AgentOptions]) -> int:
    """Run the agents of ``opts_list`` in this process until the run ends (exit codes as
    :func:`deepteams.agents.agent.run_agents`, the same loop as one agent alone)."""
    _check(opts_list)
    return run_batched(opts_list) if batched(opts_list[0]) else run_agents(opts_list)


def run_grouped_team(sc, per_process: int, out, *, run: str = "grouped", method: str = "decomposed",
                     step_timeout: float = 60.0, register_timeout: float = 600.0,
                     timeout: float = 1200.0) -> dict:
    """A broadcast run without the supervisor: the cloud server and ceil(n / K) group processes,
    forked; waits for all (``timeout`` s at most) and returns x (T, n, d_x), u (T, n, d_u) from
    the agents' result files, the exit codes and the times (for tests and benchmarks).
    """
    import os
    import select
    import traceback
    from pathlib import Path

    import numpy as np

    from deepteams.broker.server import BrokerOptions, serve
    from deepteams.common.runtime.bus import free_endpoint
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
            except BaseException:  # noqa: BLE001 - say why before the child exits
                traceback.print_exc()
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
    results = results_of(out, sc.n)
    for i in range(sc.n):
        res = results.get(i)
        if res is not None:
            x[:, i], u[:, i] = res["x"], res["u"]
    return {"x": x, "u": u, "server_code": codes[server], "group_codes": [codes[p] for p in pids[1:]],
            "wall_s": wall, "fork_s": t_forked - t0}
