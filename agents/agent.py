"""One agent as one OS process: its plant, its registration, its per-step loop.

A step reads as a short story: receive the aggregate X_t (wire), compute the action with the
agent's law (common/structures), advance the plant, publish the new state and contribution
c_i x_i' (wire). The agent knows only its own row of the team's structure and the public
parameters the cloud server computed from the registrations; it never asks which kind of team
it is in. In ``--mode predicted`` only the first aggregate is received; the agent then predicts
the next ones from its own law (Section 3C, fully decentralized).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from deepteams.agents.serve import REPORT_LINGER_S, Done, Stop, serve
from deepteams.common.errors import InfeasibleError, ProtocolError, SolverError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.bus import (
    Outbox,
    make_config,
    open_session,
    publisher_cache,
    send_report,
    use_lean_runtime,
)
from deepteams.common.runtime.cache import ProcessCache
from deepteams.common.runtime.journal import Journal, JournalView, read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import agent_keys, note_aggregate, note_result, resume_of
from deepteams.common.security import apply_tls
from deepteams.common.security.certs import agent_role
from deepteams.common.structures import AgentLaw, TeamStructure, structure_of
from deepteams.common.wire import CLOUD, Control, Deep, Keys, Params, Register, State, decode, rows

__all__ = ["AgentOptions", "Agent", "run_agent", "run_agents"]


@dataclass
class AgentOptions:
    scenario: Scenario
    agent: int
    run: str
    connect: list[str]
    method: str = "decomposed"
    out: Path | None = None
    mode: str = "broadcast"  # or "predicted": only the first aggregate is received
    register_retry: float = 1.0
    idle_timeout: float = 120.0  # give up when nothing arrives for this long
    templates: dict | None = None  # shared QP templates, built before fork
    progress_fd: int | None = None  # predicted mode: agent 0 reports its steps
    structure: TeamStructure | None = None  # built before fork; else from the scenario
    certs: Path | None = None  # mutual TLS as agent-<i> (deepteams.common.security.certs); None: plain TCP
    resume: bool = False  # a restart: resume from its journal (RUN_DIR/state, common/runtime)
    rejoin_after: float = 1.0  # silence mid-run (s) after which the agent registers again
    serve_journal: bool = False  # across hosts: serve the journal to a recorder, stay while one is there


class Agent:
    """Agent i's state between messages: on params, on deep state, step."""

    def __init__(self, opts: AgentOptions, session: zenoh.Session,
                 shared: ProcessCache | None = None, journal: Journal | None = None,
                 resume: JournalView | None = None) -> None:
        """``journal``: the process's (a group's agents share one); ``resume``: what it held
        when this process started, for a restart."""
        sc, i = opts.scenario, opts.agent
        self.opts, self.sc, self.i = opts, sc, i
        self.st = opts.structure if opts.structure is not None else structure_of(sc)
        self.keys = Keys(opts.run)
        self.shapes = self.st.shapes
        self.phase = 0  # the factors in force (re-registered when an attack starts or ends)
        self.member = self.st.member(i, 0)
        self.plant = self.st.plant(self.member)
        self.law: AgentLaw | None = None
        self.law_phase = -1  # the attack phase of the law in force
        self.law_epoch = -1  # the Params' epoch of the law in force (a permanent loss: a new one)
        self.team_n = sc.n  # the Params' n of the law in force
        self.take_global = False  # the server sends the global solution with each deep state
        self.pending: Deep | None = None
        self.k = 0
        self.u_prev = np.zeros(sc.d_u)
        self.x = np.full((sc.T, sc.d_x), np.nan)
        self.u = np.zeros((sc.T, sc.d_u))
        self.xhat = np.full((sc.T, sc.d_x), np.nan)  # the deep state this agent acted on
        self.x[0] = self.plant.x
        self.steps = 0
        self.status = "starting"
        self.max_slack = 0.0
        self.dropped = 0
        self.solve_ns = self.msg_ns = self.last_solve_ns = 0
        self.out = Outbox(session, i, shared=shared)  # shared: a group's one cache
        self.journal = journal
        if journal is not None:  # a restart continues the counts (and sequence numbers) per key
            self.out.persist(journal, resume=resume, keep=agent_keys(self.keys, i))
        self.X_prev = np.zeros((self.st.m, sc.d_x))  # the aggregate of the last step acted on
        self.resumed = False
        self.lagged = 0  # steps missed while hung (catch_up)
        self.qp_failures = 0  # steps whose law failed (no actuation instead)
        self.t_published = time.monotonic()  # when this agent last reported its state
        self.last_failure = ""
        if opts.resume and resume:
            self._resume(resume)
        self.state_key = self.keys.state(i)
        self._source = {"params": self.keys.params, "deep": self.keys.deep,
                        "stop": self.keys.ctl("stop")}

    def _resume(self, journaled: JournalView) -> None:
        """Back to the last step this agent reported before it was restarted."""
        r = resume_of(journaled, self.keys, self.i, self.shapes, self.st.m)
        if r is None:
            return  # killed before its first report: a fresh start is the same
        for k, x in r.xs.items():
            self.x[k] = x
        for k, u in r.us.items():
            self.u[k] = u
        for k, X in r.Xs.items():
            self.xhat[k] = self.st.deep_state(X)
        self.k, self.steps, self.max_slack = r.step, r.step, r.slack
        self.plant.x = r.x.copy()
        self.u_prev = r.u_prev.copy()
        self.X_prev = r.Xs.get(r.step - 1, self.X_prev)
        self.phase = self.sc.phase_index(r.step)
        self.member = self.st.member(self.i, self.phase)
        self.resumed = True

    # -- what agents/serve.py needs of a member
    @property
    def report_id(self) -> int:
        return self.i

    @property
    def report_key(self) -> str:
        return self.keys.report(self.i)

    @property
    def token_key(self) -> str:
        return self.keys.alive(self.i)

    @property
    def own_keys(self) -> tuple[str, ...]:
        return (self.keys.register(self.i), self.state_key, self.report_key)

    # -- publishing
    def publish_state(self) -> None:
        t = time.thread_time_ns()
        # Journaled first (with the aggregate it acted on, in the State's write): a state the
        # team has seen is always on disk, so a restart never resumes behind what it published
        # (it would take the broadcast for a lost one).
        if self.journal is not None and self.k > 0:
            note_aggregate(self.journal, self.i, self.k - 1, self.X_prev)
        key = self.state_key
        self.t_published = time.monotonic()
        x = self.plant.x
        # Plain float tuples (tolist): what the encoder writes as is, without converting again.
        self.out.put(key, State(
            self.i, self.k, self.out.next_seq(key), time.time_ns(), x=tuple(x.tolist()),
            contrib=tuple(self.st.contribution(self.member, x).reshape(-1).tolist()),
            u_prev=tuple(self.u_prev.tolist()), slack=self.max_slack, solve_ns=self.last_solve_ns))
        self.msg_ns += time.thread_time_ns() - t

    def publish_lagged(self) -> None:
        """The state of a step this agent went through without actuation (:meth:`catch_up`),
        published late like any other: the server's trajectory and the recording then hold
        what its plant did in the steps it was cut off or hung (the server counts it ``late``;
        its aggregate of that step had used the agent's last state). No aggregate is journaled
        with it: the agent acted on none."""
        j, x = self.k, self.plant.x
        mb = self.st.member(self.i, self.sc.phase_index(j))
        key = self.state_key
        self.t_published = time.monotonic()
        self.out.put(key, State(
            self.i, j, self.out.next_seq(key), time.time_ns(), x=tuple(x.tolist()),
            contrib=tuple(self.st.contribution(mb, x).reshape(-1).tolist()),
            u_prev=tuple(self.u_prev.tolist()), slack=self.max_slack, solve_ns=0))

    def rejoin(self) -> None:
        """Register again (header step: the current one) and repeat the states of the last two
        steps, so that a restarted cloud server can resume where the team is."""
        self.register()
        self.repeat_states((self.k - 1, self.k))

    def repeat_states(self, steps) -> None:
        """Publish again the states of these steps (as journaled: the same content, new seqs)."""
        for j in steps:
            if j < 0:
                continue
            mb = self.st.member(self.i, self.sc.phase_index(j))
            key = self.state_key
            self.out.put(key, State(
                self.i, j, self.out.next_seq(key), time.time_ns(), x=tuple(self.x[j]),
                contrib=tuple(self.st.contribution(mb, self.x[j]).reshape(-1)),
                u_prev=tuple(self.u[j - 1] if j > 0 else np.zeros(self.sc.d_u)), slack=self.max_slack,
                solve_ns=self.last_solve_ns))

    def register(self) -> None:
        key, mb = self.keys.register(self.i), self.member
        # A restart resumed at step k registers at k even before any Params came (its server
        # may be restarting too): at -1 it would send a restarted server back to step 0.
        running = self.phase > 0 or self.status == "running" or self.resumed
        self.out.put(key, Register(
            self.i, self.k if running else -1, self.out.next_seq(key), time.time_ns(),
            alpha=mb.alpha, c=tuple(mb.c), gamma=mb.gamma, r=tuple(mb.r), pid=os.getpid(),
            epoch=self.phase))

    # -- messages
    def on_params(self, p: Params) -> None:
        """New public parameters: the law from the Params' n and public vector.

        The epoch counts the phases of the run (attack boundaries and permanent losses, in step
        order; common/structures: team_phases), so this agent takes a Params of its own attack
        phase (that of the Params' step) with a newer epoch than its law's: new factors, or the
        team without an agent lost for good, from the Params' step on.
        """
        if self.sc.phase_index(max(p.step, 0)) != self.phase or p.epoch <= self.law_epoch:
            return
        public = np.array(p.public)
        self.st.check_public(public)
        first = self.law is None
        # The shared templates are the whole team's of phase 0: not for a smaller team's boxes.
        shared = self.opts.templates if self.phase == 0 and p.n == self.sc.n else None
        self.law = self.st.law(public, self.member, method=self.opts.method, templates=shared, n=p.n)
        self.law_phase, self.law_epoch, self.team_n = self.phase, p.epoch, p.n
        # The server solves the global problem of this phase (for our method): take its solution.
        self.take_global = p.solver == self.opts.method and self.opts.mode == "broadcast"
        if self.resumed and self.opts.mode == "predicted" and self.k > 0:
            self.resumed = False
            self.status = "running"
            self.publish_state()
            # Its prediction of X_k: the plan of step k - 1 again, from what it acted on then.
            self.law.act(self.k - 1, self.x[self.k - 1], self.X_prev)
            self.step_from(self.law.predict(self.k - 1, self.X_prev))
            return
        if first and (self.phase == 0 or self.resumed):
            self.resumed = False
            self.status = "running"
            self.publish_state()
        if self.pending is not None and self.pending.step == self.k:
            d, self.pending = self.pending, None
            self.on_deep(d)

    def on_deep(self, d: Deep) -> None:
        if d.step > self.k and self.law is not None and self.opts.mode == "broadcast" \
                and time.monotonic() - self.t_published > self.opts.rejoin_after:
            # The team went on while this process was hung (its broadcast was lost). Only after
            # a silence: a future step announced right after our report is a forgery.
            self.catch_up(d.step)
        if d.step != self.k:
            return  # a deep state for another step (a repeat)
        if self.law is None or self.law_phase < self.phase:
            self.pending = d  # the new factors' parameters are on their way
            return
        solution = np.array(d.glob) if d.glob and self.take_global else None
        self.step_from(rows(d.X, self.st.m, self.sc.d_x, "X"), solution)

    def catch_up(self, step: int) -> None:
        """Rejoin at ``step`` after a hang: the server used this agent's last state meanwhile;
        its plant went on without actuation (u = 0) through the steps it missed."""
        self.lagged += step - self.k
        # Its last state may have died with its session (a partition longer than the lease):
        # sent again, or the server's record of that step would lack it (the recorder gets it
        # from the publisher cache, the server does not ask).
        self.repeat_states((self.k,))
        while self.k < step:
            self.u[self.k] = 0.0
            self.u_prev = np.zeros(self.sc.d_u)
            self.plant.advance(self.k, self.u_prev)
            self.k += 1
            self.x[self.k] = self.plant.x
            self.publish_lagged()
        if self.sc.phase_index(step) != self.phase:  # the factors changed meanwhile
            self.phase = self.sc.phase_index(step)
            self.member = self.st.member(self.i, self.phase)
            self.register()

    def step_from(self, X: np.ndarray, solution: np.ndarray | None = None) -> None:
        """Step on X (and the server's global solution, if any); in predicted mode go on with
        the own predictions until the end."""
        while True:
            self.step(X, solution)
            if self.opts.mode != "predicted":
                return
            solution = None
            # Fully decentralized (Section 3C): predict the next aggregate from the own law.
            X = self.law.predict(self.k - 1, X)

    def step(self, X: np.ndarray, solution: np.ndarray | None = None) -> None:
        """Act on the aggregate X (m, d_x) at step k, advance, publish; Done after the last step.

        ``solution``: the global problem's solution the server sent with X (None: solve it)."""
        sc, k = self.sc, self.k
        self.xhat[k] = self.st.deep_state(X)
        self.X_prev = X
        t = time.thread_time_ns()
        try:
            try:
                u = self.law.act(k, self.plant.x, X, solution)
            except ProtocolError:  # a solution that does not fit this step: solve it here
                self.dropped += 1
                u = self.law.act(k, self.plant.x, X)
            if not np.isfinite(u).all():
                raise SolverError(f"agent {self.i}: a non-finite action at step {k}")
        except (SolverError, InfeasibleError) as exc:
            # No single message may kill an agent: a QP that fails (a corrupted aggregate, say)
            # gives no actuation this step, inside every box (they contain 0); counted.
            u = np.zeros(sc.d_u)
            self.qp_failures += 1
            self.last_failure = f"step {k}: {exc}"
        self.last_solve_ns = time.thread_time_ns() - t
        self.solve_ns += self.last_solve_ns
        self.max_slack = max(self.max_slack, self.law.last_slack)
        self.u[k] = u
        self.steps = k + 1
        if self.opts.progress_fd is not None:
            os.write(self.opts.progress_fd, b"s")
        if k == sc.T - 1:
            self.status = "finished"
            raise Done
        self.plant.advance(k, u)
        self.u_prev = u
        self.k = k = k + 1
        self.x[k] = self.plant.x
        if k in sc.phase_starts:  # new factors from this step: register them, then report
            self.phase = sc.phase_index(k)
            self.member = self.st.member(self.i, self.phase)
            self.register()
        self.publish_state()

    def on_stop(self, c: Control) -> None:
        """The run's stop (agents/serve.py first hands over the deep states it overtook)."""
        if self.status != "finished":
            self.status = "stopped: " + c.reason
        raise Done

    def handle(self, tag: str, payload: bytes, key: str | None = None) -> None:
        """One message; ProtocolError when it is malformed or does not fit this run.

        Parameters, deep states and stops are taken only from the server's own keys (the
        subscriptions are exact; ``key``, when given, is checked too) with the server as sender;
        in a secure run the router lets no one else put on them.
        """
        if key is not None and key != self._source[tag]:
            raise ProtocolError(f"a {tag} message on {key!r}, expected {self._source[tag]!r}")
        t = time.thread_time_ns()
        if tag == "params":
            p = decode(payload, self.shapes, expect=Params, sender=CLOUD)
            if not 1 <= p.n <= self.sc.n:  # fewer after a permanent loss, never more
                raise ProtocolError(f"params for n = {p.n}, this run has n = {self.sc.n}")
            self.msg_ns += time.thread_time_ns() - t
            self.on_params(p)
        elif tag == "stop":
            self.on_stop(decode(payload, self.shapes, expect=Control, sender=CLOUD))
        else:
            d = decode(payload, self.shapes, expect=Deep, sender=CLOUD)
            if not 0 <= d.step < self.sc.T:  # the server broadcasts steps 0 .. T - 1 only
                raise ProtocolError(f"a deep state for step {d.step}, this run has steps 0..{self.sc.T - 1}")
            self.msg_ns += time.thread_time_ns() - t
            self.on_deep(d)

    def result(self, counters: dict, cpu_ns: int) -> dict:
        return {"agent": self.i, "steps": self.steps, "status": self.status, "max_slack": self.max_slack,
                "finished_at": time.time(), "dropped": self.dropped, "lagged": self.lagged,
                "qp_failures": self.qp_failures, "last_failure": self.last_failure,
                "epoch": self.law_epoch, "team_n": self.team_n,
                "solve_ns": self.solve_ns, "msg_ns": self.msg_ns, "cpu_ns": cpu_ns, **counters}


def run_agent(opts: AgentOptions) -> int:
    """Run agent ``opts.agent`` until the run ends. Exit codes: 0 done, 3 interrupted, 1 failed."""
    return run_agents([opts])


def run_agents(opts_list: list[AgentOptions]) -> int:
    """Run these agents (one, or a group of ``--agents-per-process``) on one Zenoh session until
    the run ends; each keeps its own keys, token, checkpoint and result. The server's parameters,
    deep states and stop are subscribed once and handed to every agent in agent order
    (agents/serve.py). Exit codes: 0 done, 3 interrupted, 1 failed (an agent timed out)."""
    first = opts_list[0]
    stop = Stop()
    journal, journaled = _journal(opts_list)
    if all(_reported_last_step(o, journaled) for o in opts_list):
        return _finish_resumed(opts_list, journal, journaled)
    cpu0 = time.process_time_ns()
    use_lean_runtime()  # Zenoh's threads: one worker (common.bus.LEAN_RUNTIME)
    conf = make_config("client", connect=first.connect)
    if first.certs is not None:  # one session, one identity: a single agent (the group refuses it)
        apply_tls(conf, first.certs, agent_role(first.agent))
    with open_session(conf, f"agent {first.agent}") as session:
        # A group keeps its agents' samples in one cache behind one queryable (common/runtime/cache.py).
        shared = ProcessCache(session, Keys(first.run).root, publisher_cache()) \
            if len(opts_list) > 1 and publisher_cache() > 0 else None
        agents = [Agent(o, session, shared, journal, journaled) for o in opts_list]
        code, counters = serve(session, first, agents, stop, journal)
    cpu = (time.process_time_ns() - cpu0) // len(agents)  # the process's CPU, shared evenly
    for a, c in zip(agents, counters, strict=True):
        _write_result(a, a.result(c, cpu))
        a.out.close()
    return code


FINISH_CONNECT_MS = 2000  # a restart after the last step: how long to try to send the Report
RESTORED_LINGER_S = 1.0  # ... and, with a restored cache, how much longer to serve it


def _journal(opts_list: list[AgentOptions]) -> tuple[Journal | None, JournalView | None]:
    """This process's journal (``RUN_DIR/state``: one per process, a group's too) and, for a
    restart, what its predecessors journaled."""
    first = opts_list[0]
    if first.out is None:
        return None, None
    path = RunDir(first.out).group([o.agent for o in opts_list])
    journal = Journal(path, first.run, fresh=not first.resume)
    return journal, (read_journal(path, first.run) if first.resume else None)


def _reported_last_step(o: AgentOptions, journaled: JournalView | None) -> bool:
    """A restart whose journal already holds the state of the run's last step."""
    if not o.resume or not journaled:
        return False
    st = o.structure if o.structure is not None else structure_of(o.scenario)
    r = resume_of(journaled, Keys(o.run), o.agent, st.shapes, st.m)
    return r is not None and r.step == o.scenario.T - 1


def _finish_resumed(opts_list: list[AgentOptions], journal: Journal | None,
                    journaled: JournalView | None) -> int:
    """Killed after reporting the last step's state: its last action is u_T = 0 (no horizon
    left), so only the result file and the closing Report are left to do. The Report goes out
    if the server still listens (it waits for the agents' Reports), else the result is written
    without it."""
    first = opts_list[0]
    keys = Keys(first.run)
    conf = make_config("client", connect=first.connect, connect_timeout_ms=FINISH_CONNECT_MS)
    if first.certs is not None:
        apply_tls(conf, first.certs, agent_role(first.agent))
    cpu0 = time.process_time_ns()

    def finish(session) -> list[Agent]:
        agents = [Agent(o, session, None, journal, journaled) for o in opts_list]
        for a in agents:
            a.steps, a.status = a.sc.T, "finished"  # u[T - 1] stays 0
        return agents

    try:
        with open_session(conf, f"agent {first.agent}") as session:
            agents = finish(session)
            # The token too: back, it makes a recorder ask for what the killed process had
            # published that no recorder got (its restored cache: common/runtime/restored.py).
            tokens = [session.liveliness().declare_token(keys.alive(a.i)) for a in agents]
            for a in agents:
                send_report(a.out, keys.report(a.i), a.i, a.k)
            restored = any(a.out.restored is not None for a in agents)
            time.sleep(REPORT_LINGER_S + (RESTORED_LINGER_S if restored else 0.0))
            for t in tokens:
                t.undeclare()
            counters = [a.out.counters() for a in agents]
    except Exception:  # noqa: BLE001 - zenoh raises its own error type: the server is gone
        agents = finish(None)
        counters = [a.out.counters() for a in agents]
    cpu = (time.process_time_ns() - cpu0) // len(agents)
    for a, c in zip(agents, counters, strict=True):
        _write_result(a, a.result(c, cpu))
        a.out.close()
    return 0


def _write_result(agent: Agent, meta: dict) -> None:
    """The agent's result, the last fact of its journal (common/runtime/views.py)."""
    if agent.journal is not None:
        note_result(agent.journal, agent.i, agent.x, agent.u, agent.xhat, meta)
