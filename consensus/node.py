"""One agent of ``--mode consensus``: its plant, and K rounds with its neighbours per step.

No cloud server is in the loop. Zenoh runs in peer mode; agent i listens on its own endpoint
and connects only to its neighbours with a smaller id, so the Zenoh links are the graph's edges.
It publishes only its own keys and subscribes only to its neighbours' round keys: per step it
sends K round messages and receives K times its degree. Rounds are tagged (step, round). A
neighbour late by more than ``round_timeout`` is replaced by its last value, and the event is
counted. The rounds run on the agent's contribution c_i x_i' (m d_x numbers), so after K rounds
it holds an estimate of the team's aggregate X (common/structures), whatever the structure.
Registration (the public parameters) is exact: every agent floods its registration (c_i,
gamma_i, r_i) along the graph in ``diameter`` rounds (deepteams.consensus.flood), so every node
knows all n registrations and computes the public parameters as the cloud server does
(``TeamStructure.public`` in agent order): the same bits.

A restarted peer (``resume``) rejoins exactly: it connects to every neighbour, repeats its rounds
of the step before the one it resumes at (deepteams.consensus.journal: a neighbour may still be
in that step) and asks its neighbours to repeat theirs of this and the last step (a Round of
round :data:`REJOIN`, answered at most :data:`REJOIN_ANSWERS` times per neighbour and step).
The request does not depend on the order in which a neighbour learns of the old process's end
and the new one's token (liveliness), which is not fixed: neighbours also repeat their rounds
when they see the token of a neighbour come back after it was gone.

Across hosts (``router``: ``deepteams agent --mode consensus``, deepteams.broker.collector) the
node is a client of the broker's router instead, which forwards its rounds to the neighbours
subscribed to them (all links through the router: Zenoh routers do not broker between peers in
peer mode without gossip, which stays off); the rounds, hence the numbers, are the same. It
takes no step before the broker's token, declared once its subscriptions are in place, has
reached it (:meth:`Node.wait_for_broker`), and at its end it answers the broker's query for its result
(:func:`offer_result`).

With ``certs`` (``deepteams run --mode consensus --secure``) every link is ``tls/`` with mutual
TLS as ``agent-<i>``, and the peer's own access control (default deny) admits neighbour j only
on ``agent/<j>/**`` of this run and forwards to it only agent i's keys; a recorder (a peer every
agent connects to) may subscribe to everything (deepteams.common.security.peer_access_control).
"""

from __future__ import annotations

import io
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from deepteams.common.control.rhc import HorizonTemplate
from deepteams.common.errors import ProtocolError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.bus import (
    Outbox,
    make_config,
    open_session,
    publisher_cache,
    send_report,
    use_lean_runtime,
)
from deepteams.common.runtime.journal import Journal, JournalView, read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import (
    note_aggregate,
    note_public,
    note_result,
    public_of,
    resume_of,
    rounds_of,
)
from deepteams.common.security import peer_access_control, secure_config, tls_endpoint
from deepteams.common.security.certs import agent_role
from deepteams.common.structures import AgentLaw, TeamStructure, structure_of
from deepteams.common.wire import (
    CLOUD,
    Control,
    Keys,
    Register,
    Round,
    State,
    decode,
    decode_round,
    encode_round,
)
from deepteams.consensus.flood import run_flood
from deepteams.consensus.iterate import chebyshev_omegas
from deepteams.consensus.mailbox import RoundMailbox
from deepteams.consensus.protocol import Topology, fingerprint

__all__ = ["NodeOptions", "run_node", "result_key", "result_bytes", "RESULT_LIMIT"]

REGISTRATION = -1  # the step tag of the registration rounds
REJOIN = -1  # the round tag of a restarted peer's request: repeat your rounds of this and the last step
REJOIN_ANSWERS = 3  # requests answered per neighbour and step (a restart or two; not a flood)


@dataclass
class NodeOptions:
    scenario: Scenario
    agent: int
    run: str
    endpoints: list[str]  # every agent's listen endpoint, by id
    topology: Topology
    accel: str | None = None
    extra_connect: list[str] = field(default_factory=list)  # e.g. a recorder
    method: str = "decomposed"
    out: Path | None = None
    round_timeout: float = 5.0
    start_timeout: float = 60.0
    templates: dict[int, HorizonTemplate] | None = None
    progress_fd: int | None = None
    structure: TeamStructure | None = None  # built before fork; else from the scenario
    certs: Path | None = None  # mutual TLS as agent-<i> and this peer's access control
    resume: bool = False  # a restart: resume from its journal (RUN_DIR/state) at its last step
    # Multi-host (``deepteams agent --mode consensus``): a client of the broker's router at these
    # endpoints, every link through it (no listen endpoint, ``endpoints`` unused); at its end
    # it answers the broker's query for its result (agent/<i>/result), waiting for it up to
    # ``result_timeout`` seconds.
    router: list[str] = field(default_factory=list)
    result_timeout: float = 60.0


def node_config(opts: NodeOptions) -> zenoh.Config:
    """Peer mode: listen on the own endpoint, connect to the lower-id neighbours (and extras).
    With ``router`` (across hosts): a client of the broker's router, which forwards every round
    and whose access control (deepteams.common.security.acl.consensus_router_access_control)
    admits agent i's subscriptions to its neighbours' rounds only."""
    i, topo = opts.agent, opts.topology
    if opts.router:
        conf = make_config("client", connect=list(opts.router))
        if opts.certs is not None:
            for ep in opts.router:
                tls_endpoint(ep, "--connect", strict=True)
            secure_config(conf, opts.certs, agent_role(i))
        return conf
    # A restarted peer connects to every neighbour: the links of the higher ids died with it.
    connect = [opts.endpoints[j] for j in topo.neighbors(i) if j < i or opts.resume] + opts.extra_connect
    conf = make_config("peer", listen=[opts.endpoints[i]], connect=connect)
    if opts.certs is not None:
        for ep in [opts.endpoints[i], *connect]:
            tls_endpoint(ep, "endpoints", strict=True)
        acl = peer_access_control(opts.run, i, topo.neighbors(i), recorder=bool(opts.extra_connect))
        secure_config(conf, opts.certs, agent_role(i), acl)
    return conf


class _Stopped(Exception):
    pass


class Node:
    def __init__(self, opts: NodeOptions, session: zenoh.Session, journal: Journal | None = None,
                 resume: JournalView | None = None) -> None:
        self.opts = opts
        self.i = opts.agent
        self.keys = Keys(opts.run)
        self.topo = opts.topology
        self.nbrs = self.topo.neighbors(self.i)
        self.w_ii = float(self.topo.W[self.i, self.i])
        self.w_ij = [float(self.topo.W[self.i, j]) for j in self.nbrs]
        self.inbox = RoundMailbox()
        # The publishers' caches serve a restarted recorder only: without one (no extra
        # endpoint to connect to, no router a recorder may join) plain publishers do, at less
        # cost per put. Round keys carry
        # R messages a step: their caches keep as many steps as the others'.
        cache = publisher_cache() if opts.extra_connect or opts.router else 0
        self.out = Outbox(session, self.i, cache=cache * max(1, int(self.topo.rounds)) if cache else 0)
        if journal is not None:  # a restart continues the counts (and sequence numbers) per key
            self.out.persist(journal, resume=resume)
        self.stop = False
        self.stopped: str | None = None  # the broker's ctl/stop reason (across hosts)
        self.buffer: dict[tuple[int, int], dict[int, tuple[float, ...]]] = {}
        self.last: dict[int, tuple[float, ...]] = {}
        self.gone: set[int] = set()
        self.late = 0
        self.timeouts = 0  # rounds that waited out the round timeout
        self.polls = 0  # waits in rounds that ended on the 0.25 s poll, nothing having woken them
        self.dropped = 0
        self.step = REGISTRATION  # the step of the rounds in progress (rounds(), flood())
        self.answered: dict[int, tuple[int, int]] = {}  # neighbour -> (step, rejoin requests answered)
        self.subs = [self.inbox.subscribe(session, self.keys.round(j), j) for j in self.nbrs]
        self.subs.append(self.inbox.liveliness(session, self.keys.all_alive))
        if opts.router:  # across hosts: the broker stops the run when it fails (a peer lost for good)
            self.subs.append(self.inbox.control(session, self.keys.ctl("stop")))
        self.present: set[int] = set()
        self.sent: dict[tuple[int, int], list[tuple[float, ...]]] = {}  # this and the last step's rounds
        # registration flood messages: (step, round) -> sender -> chunk -> z
        self.flood_buf: dict[tuple[int, int], dict[int, dict[int, tuple[float, ...]]]] = {}

    def _resend(self) -> None:
        """Repeat the rounds of this and the last step: a restarted neighbour missed them."""
        for (step, r), zs in sorted(self.sent.items()):
            for z in zs:
                self.out.put(self.keys.round(self.i), Round(
                    self.i, step, self.out.next_seq(self.keys.round(self.i)), time.time_ns(), round=r, z=z))

    def _handle(self, item) -> None:
        tag, payload = item
        if type(tag) is int:  # a round message of neighbour tag
            self._round(tag, payload)
            return
        if tag == "stop":
            try:
                c = decode(payload, expect=Control, sender=CLOUD)
            except ProtocolError:
                self.dropped += 1
                return
            self.stopped = c.reason or "stopped"
            self.stop = True
            return
        if tag in ("alive", "gone"):
            key = payload
            try:
                j = self.keys.sender_of(key)
            except ProtocolError:
                return
            if tag == "alive":
                self.present.add(j)
                if j in self.gone:  # back after a restart: it is waiting for our rounds
                    self.gone.discard(j)
                    self._resend()
            elif j in self.nbrs:
                self.gone.add(j)

    def _round(self, j: int, payload: bytes) -> None:
        try:
            step, r, z = decode_round(payload, j)
        except ProtocolError:
            self.dropped += 1
            return
        if r < 0:
            if r == REJOIN and not z:
                self._answer(j)
            else:
                self.dropped += 1
            return
        if step < 0:  # a registration flood message: [chunks, chunk, entries...]
            if len(z) < 2 or not 1 <= z[0] == int(z[0]) or not 0 <= z[1] == int(z[1]) < z[0]:
                self.dropped += 1
                return
            self.flood_buf.setdefault((step, r), {}).setdefault(j, {})[int(z[1])] = z
            return
        got = self.buffer.get((step, r))
        if got is None:
            got = self.buffer[(step, r)] = {}
        got[j] = z

    def _answer(self, j: int) -> None:
        """Neighbour j was restarted and asks for our rounds of this and the last step."""
        step, count = self.answered.get(j, (self.step, 0))
        if step != self.step:
            count = 0
        if count >= REJOIN_ANSWERS:
            self.dropped += 1
            return
        self.answered[j] = (self.step, count + 1)
        self._resend()

    def rejoin(self, step: int, previous: list[tuple[float, ...]] | None) -> None:
        """A restart resuming at ``step``: repeat our rounds of the step before (``previous``,
        from the journal) and ask the neighbours for theirs."""
        if previous is not None:
            for r, z in enumerate(previous):
                self.sent[(step - 1, r)] = [z]
            self._resend()
        key = self.keys.round(self.i)
        self.out.put(key, Round(self.i, step, self.out.next_seq(key), time.time_ns(), round=REJOIN, z=()))

    def drain(self) -> None:
        items = self.inbox.items
        while items:
            self._handle(items.popleft())
        if self.stop:
            raise _Stopped

    def pump(self, timeout: float, missing: int = 0) -> None:
        """Handle what has arrived; if nothing had, wait up to ``timeout`` for ``missing`` more
        round messages (0: for anything)."""
        if self.stop:
            raise _Stopped
        if self.inbox.arm(missing if missing > 0 else -1):  # -1: only liveliness or wake
            self.inbox.wait(timeout)
        self.drain()

    def wait_for_neighbours(self, timeout: float | None = None) -> None:
        """Every neighbour's token seen: its subscription to our key has reached us too.
        TimeoutError after ``timeout`` (default: the start timeout)."""
        deadline = time.monotonic() + (self.opts.start_timeout if timeout is None else timeout)
        while not set(self.nbrs) <= self.present:
            if time.monotonic() > deadline:
                missing = sorted(set(self.nbrs) - self.present)
                raise TimeoutError(f"agent {self.i}: neighbours {missing} never appeared")
            self.pump(0.05)

    def wait_for_broker(self, timeout: float | None = None) -> None:
        """Across hosts: until the broker's token (``Keys.collector_alive``, declared once its
        subscriptions are in place) has reached this peer, so the broker sees this peer's token,
        its States and its end. Its router accepts peers before it subscribes (its session
        opens ~0.5 s after it listens, more on a loaded machine): a peer that stepped meanwhile,
        and was lost, was never seen by it. (A subscriber matching this peer's keys would not
        do: a recorder of the run's ``**`` started first is one.) TimeoutError after
        ``timeout`` (default: the start timeout)."""
        there = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:  # Zenoh's thread: only sets the flag
            if sample.kind == zenoh.SampleKind.PUT:
                there.set()

        wait = self.opts.start_timeout if timeout is None else timeout
        deadline = time.monotonic() + wait
        sub = self.out.session.liveliness().declare_subscriber(self.keys.collector_alive, on_token,
                                                               history=True)
        try:
            while not there.is_set():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"agent {self.i}: no broker ready (its token "
                                       f"{self.keys.collector_alive}) within {wait:g} s (is `deepteams "
                                       f"broker --mode consensus --run {self.opts.run}` running?)")
                self.pump(0.02)
        finally:
            sub.undeclare()

    def forget(self, step: int) -> None:
        for key in [key for key in self.sent if key[0] != step and (key[0] < 0 or key[0] < step - 1)]:
            del self.sent[key]

    def flood(self, step: int, mine: tuple[float, ...], R: int, n: int, width: int,
              check=None) -> dict[int, tuple[float, ...]]:
        """The registration flood (deepteams.consensus.flood) on this node's graph and timeout."""
        self.step = step
        return run_flood(self, step, mine, R, n, width, self.opts.round_timeout, self.topo.adj, check)

    def rounds(self, step: int, z0: np.ndarray, R: int, omegas: np.ndarray,
               last_step: bool = False) -> np.ndarray:
        """R synchronous rounds from z0 (m,): plain Python floats, one wakeup per round.

        ``last_step``: the run's last step. A neighbour gone (its token) that missed a round's
        timeout is then waited for one round timeout more in all (a grace shared by the rounds
        that follow), not one per round: having finished the run it sends no more (a peer
        restarted in the last step, whose neighbours finish and leave meanwhile, waited out all
        R round timeouts: 50 s at R = 10); its value is then its last one, as after a timeout.
        Back within the grace (restarted), it is waited for as any neighbour, so the estimate is
        the one waiting gives; back later, it is waited for again from then on."""
        z_prev = z = tuple(float(a) for a in np.asarray(z0, dtype=float).reshape(-1))
        size = len(z)
        # Keep this step's rounds and the previous step's: a neighbour restarted from its last
        # report may resume one step behind.
        self.forget(step)
        self.step = step
        for key in [key for key in self.buffer if 0 <= key[0] < step]:  # repeats of past steps
            del self.buffer[key]
        key = self.keys.round(self.i)
        out, nbrs, buffer, last, sent = self.out, self.nbrs, self.buffer, self.last, self.sent
        w_ii, w_ij = self.w_ii, self.w_ij
        timeout = self.opts.round_timeout
        omegas = [float(o) for o in omegas]
        degree, me = len(nbrs), self.i
        inbox, handle, on_round = self.inbox, self._handle, self._round
        items = inbox.items
        gone = self.gone
        skip: set[int] = set()  # the last step: gone neighbours that missed a round's timeout
        grace_until = 0.0  # ... waited for until then, in whichever round
        for r in range(R):
            sent[(step, r)] = [z]
            seq = out.next_seq(key)
            out.put_payload(key, encode_round(me, step, seq, time.time_ns(), r, z), seq)
            deadline = None
            while True:
                while items:  # what has arrived (buffered by sender: only neighbours')
                    item = items.popleft()
                    if type(item[0]) is int:  # a neighbour's round: _handle's common case
                        on_round(*item)
                    else:
                        handle(item)
                if self.stop:
                    raise _Stopped
                got = buffer.get((step, r))
                # Also a neighbour whose process died: restarted, it resumes this round, and
                # waiting for it (up to the round timeout) keeps the estimates exact.
                missing = degree if got is None else degree - len(got)
                if not missing:
                    break
                now = time.monotonic()
                away = 0  # of the missing: gone neighbours past a timeout of this step
                if skip:
                    skip.intersection_update(gone)  # one that came back is a neighbour again
                    away = sum(1 for j in skip if got is None or j not in got)
                    if away == missing and now >= grace_until:
                        self.late += missing  # only they are missing, past their grace
                        break
                if deadline is None:
                    deadline = now + timeout
                remaining = deadline - now
                if remaining <= 0:
                    self.late += missing
                    self.timeouts += 1
                    if last_step:
                        new = {j for j in nbrs if j in gone and (got is None or j not in got)} - skip
                        if new:
                            skip |= new
                            grace_until = now + timeout
                    break
                if away == missing:
                    remaining = min(remaining, grace_until - now)
                # Armed for the others only: the gone ones wake this loop with their token.
                if inbox.arm(missing - away) and not inbox.wait(min(remaining, 0.25)):
                    self.polls += 1  # (arm False: something arrived meanwhile: handle it first)
            got = buffer.pop((step, r), None) or {}
            mixed = [w_ii * a for a in z]
            for j, w in zip(nbrs, w_ij, strict=True):
                v = got.get(j)
                if v is None or len(v) != size:  # late or gone: its last value, else ours
                    prev = last.get(j)
                    v = prev if prev is not None and len(prev) == size else z
                last[j] = v
                mixed = [a + w * b for a, b in zip(mixed, v, strict=True)]
            omega = omegas[r]
            if omega != 1.0:
                mixed = [omega * a + (1.0 - omega) * b for a, b in zip(mixed, z_prev, strict=True)]
            z_prev, z = z, tuple(mixed)
        return np.array(z)


def _omegas(accel: str | None, rho: float, R: int) -> np.ndarray:
    if accel == "chebyshev" and rho > 1e-9:
        return chebyshev_omegas(rho, R)
    return np.ones(R)


def run_node(opts: NodeOptions) -> int:
    """Run one consensus agent until the run ends. Exit codes: 0 done, 3 interrupted, 1 failed."""
    sc, i = opts.scenario, opts.agent
    keys = Keys(opts.run)
    topo = opts.topology
    st = opts.structure if opts.structure is not None else structure_of(sc)
    m, d = st.m, sc.d_x
    member = st.member(i, 0)
    plant = st.plant(member)
    X = np.full((sc.T, sc.d_x), np.nan)
    U = np.zeros((sc.T, sc.d_u))
    est = np.full((sc.T, sc.d_x), np.nan)
    X[0] = plant.x
    # One journal (RUN_DIR/state/agent-<i>.jnl): its States and Rounds, the aggregates it acted
    # on, its public parameters and its result; a restart resumes from what it holds.
    path = RunDir(opts.out).agent(i) if opts.out is not None else None
    journal = Journal(path, opts.run, fresh=not opts.resume) if path is not None else None
    journaled = read_journal(path, opts.run) if journal is not None and opts.resume else None
    resume = resume_of(journaled, keys, i, st.shapes, m) if journaled else None
    conf = node_config(opts)
    status, code = "starting", 0
    steps = 0
    solve_ns = msg_ns = last_solve = 0
    max_slack = 0.0
    registered_at = None
    cpu0 = time.process_time_ns()
    use_lean_runtime()  # Zenoh's threads: one worker (common.bus.LEAN_RUNTIME)
    with open_session(conf, f"consensus peer {opts.agent}") as session:
        node = Node(opts, session, journal, journaled)

        def on_signal(signum, _frame) -> None:
            node.stop = True
            node.inbox.wake()

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, on_signal)
            signal.signal(signal.SIGTERM, on_signal)
        _LIVE.append(node)  # a group's (run_nodes): stopped by its process's signal handler
        token = session.liveliness().declare_token(keys.alive(i))
        out = node.out

        def register(phase: int, step: int) -> tuple[AgentLaw, object]:
            """Registration by flooding the registrations over the graph, then the structure's
            exact public parameters; rerun whenever the factors change (attacks)."""
            mb = st.member(i, phase)
            out.put(keys.register(i), Register(i, step, out.next_seq(keys.register(i)),
                                               time.time_ns(), alpha=mb.alpha, c=tuple(mb.c),
                                               gamma=mb.gamma, r=tuple(mb.r), pid=os.getpid(),
                                               epoch=phase))
            n, dx = topo.adj.shape[0], sc.d_x
            width = st.m + 1 + dx

            def check(a: int, entry: tuple[float, ...]) -> None:
                st.check_member(a, np.array(entry[:st.m]), entry[st.m])

            mine = (*np.asarray(mb.c, dtype=float).reshape(-1).tolist(), float(mb.gamma),
                    *np.asarray(mb.r, dtype=float).reshape(-1).tolist())
            known = node.flood(REGISTRATION - phase, mine, topo.registration_rounds, n, width, check)
            E = np.array([known[a] for a in range(n)], dtype=float).reshape(n, width)
            # Exactly what the cloud server computes from the registrations, in agent order.
            public = st.public(np.ascontiguousarray(E[:, :st.m]), np.ascontiguousarray(E[:, st.m]),
                               np.ascontiguousarray(E[:, st.m + 1:]))
            st.check_public(public)
            if journal is not None:  # what a restart of this agent will need
                note_public(journal, i, phase, public)
            law = st.law(public, mb, method=opts.method,
                         templates=opts.templates if phase == 0 else None)
            return law, mb

        def resumed(phase: int) -> tuple[AgentLaw, object]:
            mb = st.member(i, phase)
            public = public_of(journaled, i, phase) if journaled else None
            if public is None:
                raise TimeoutError(f"agent {i}: its journal holds no public parameters of phase {phase}")
            return st.law(public, mb, method=opts.method), mb

        try:
            if opts.router:  # across hosts: not a step before the broker can see it
                node.wait_for_broker()
            # Restarted in the last step: its neighbours may have finished and gone. Its last
            # action counts 0 (u_T = 0, no horizon left), its state is in the checkpoint, so
            # with no neighbour back within a round timeout it is done (it used to wait for
            # them for the start timeout, fail, and fail the run after its restarts).
            last = resume is not None and resume.step == sc.T - 1
            alone = False
            try:
                node.wait_for_neighbours(opts.round_timeout if last else None)
            except TimeoutError:
                if not last:
                    raise
                alone = True
            if opts.extra_connect and not alone:  # a recorder: wait until it subscribes to what we publish
                pub = out.publisher(keys.register(i))
                deadline = time.monotonic() + opts.start_timeout
                while not pub.matching_status.matching:
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"agent {i}: the recorder never subscribed")
                    node.pump(0.01)
            k0 = 0
            u_prev = np.zeros(sc.d_u)
            Xhat_prev = np.zeros((m, d))
            if resume is not None:  # back at the last step it reported before it was restarted
                k0 = resume.step
                for k, xk in resume.xs.items():
                    X[k] = xk
                for k, uk in resume.us.items():
                    U[k] = uk
                for k, Xk in resume.Xs.items():
                    est[k] = st.deep_state(Xk)
                plant.x, u_prev, max_slack, steps = resume.x.copy(), resume.u_prev.copy(), resume.slack, k0
                Xhat_prev = resume.Xs.get(k0 - 1, Xhat_prev)
                ctrl, member = resumed(sc.phase_index(k0))
                if alone:
                    k0 = steps = sc.T
                else:
                    node.rejoin(k0, rounds_of(journaled, keys, i, k0 - 1, topo.rounds))
            else:
                ctrl, member = register(0, -1)
            registered_at = time.time()
            status = "running"
            omegas = _omegas(opts.accel, topo.rho, topo.rounds)
            for k in range(k0, sc.T):
                if k > 0 and k in sc.phase_starts and not (resume is not None and k == k0):
                    phase = sc.phase_index(k)
                    ctrl, member = register(phase, k)
                t = time.thread_time_ns()
                contrib = st.contribution(member, plant.x).reshape(-1)
                if journal is not None and k > 0:  # with the State, before anyone sees step k
                    note_aggregate(journal, i, k - 1, Xhat_prev)
                out.put(keys.state(i), State(i, k, out.next_seq(keys.state(i)), time.time_ns(),
                                             # plain floats: the encoder's fast path
                                             x=tuple(plant.x.tolist()), contrib=tuple(contrib.tolist()),
                                             u_prev=tuple(np.asarray(u_prev, dtype=float).tolist()),
                                             slack=max_slack,
                                             solve_ns=last_solve))
                Xhat = node.rounds(k, contrib, topo.rounds, omegas, last_step=k == sc.T - 1).reshape(m, d)
                Xhat_prev = Xhat
                msg_ns += time.thread_time_ns() - t
                est[k] = st.deep_state(Xhat)
                t = time.thread_time_ns()
                u = ctrl.act(k, plant.x, Xhat)
                last_solve = time.thread_time_ns() - t
                solve_ns += last_solve
                max_slack = max(max_slack, ctrl.last_slack)
                U[k] = u
                steps = k + 1
                if opts.progress_fd is not None:
                    os.write(opts.progress_fd, b"s")
                if k < sc.T - 1:
                    plant.advance(k, u)
                    u_prev = u
                    X[k + 1] = plant.x
            status = "finished"
        except _Stopped:
            if node.stopped is not None:  # the broker's stop: the run is over, not this peer broken
                status = f"stopped: {node.stopped}"
            else:
                status, code = "interrupted", 3
        except TimeoutError as exc:
            status, code = f"failed: {exc}", 1
        send_report(out, keys.report(i), i, steps)

        def meta() -> dict:
            return {"agent": i, "steps": steps, "status": status, "max_slack": max_slack,
                    "dropped": node.dropped, "late": node.late, "solve_ns": solve_ns, "msg_ns": msg_ns,
                    "cpu_ns": time.process_time_ns() - cpu0, "registered_at": registered_at,
                    "finished_at": time.time(), "degree": len(topo.neighbors(i)),
                    "consensus": fingerprint(topo, opts.accel), **out.counters()}

        result = None
        noted = bool(opts.router) and status == "finished"
        if noted:  # across hosts: the broker asks for the result once it has the Report
            result = meta()
            if journal is not None:
                note_result(journal, i, X, U, est, result)
            if not offer_result(session, keys, i, result_bytes(X, U, est, result), opts.result_timeout):
                print(f"deepteams consensus peer {i}: the broker did not ask for its result within "
                      f"{opts.result_timeout:g} s (it stays in {path})", file=sys.stderr)
        else:
            time.sleep(0.2)  # let the last round and the report leave before closing (peer links)
        token.undeclare()
        for s in node.subs:
            s.undeclare()
        if result is None:
            result = meta()
        _LIVE.remove(node)
    if journal is not None and not noted:
        note_result(journal, i, X, U, est, result)
    out.close()
    return code


_LIVE: list = []  # the nodes running in this process (several in a group)


def run_nodes(opts_list: list[NodeOptions]) -> int:
    """Several consensus peers in one process (``--agents-per-process K``, unbatched): each its
    own thread, Zenoh session, endpoint and journal, exactly as one per process; SIGINT and SIGTERM
    stop them all. The exit code is the worst of theirs (0 done, 3 interrupted, 1 failed)."""
    codes: dict[int, int] = {}

    def one(o: NodeOptions) -> None:
        code = 1
        try:
            code = run_node(o)
        finally:
            codes[o.agent] = code

    def on_signal(signum, _frame) -> None:
        for node in list(_LIVE):
            node.stop = True
            node.inbox.wake()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    threads = [threading.Thread(target=one, args=(o,), name=f"consensus peer {o.agent}") for o in opts_list]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    worst = [c for c in codes.values() if c != 0]
    return 0 if not worst and len(codes) == len(opts_list) else (1 if 1 in worst or not worst else max(worst))


RESULT_LIMIT = 64 << 20
"""The largest result a broker accepts (bytes): a peer's x, u and xhat of T steps plus its meta."""


def result_key(keys: Keys, i: int) -> str:
    """Where peer i answers the broker's query for its result (deepteams broker --mode consensus)."""
    return keys.result(i)


def result_bytes(x: np.ndarray, u: np.ndarray, xhat: np.ndarray, meta: dict) -> bytes:
    """A peer's result as the broker receives it: the npz of its journal's result record."""
    buf = io.BytesIO()
    np.savez(buf, x=x, u=u, xhat=xhat, meta=np.array(json.dumps(meta)))
    return buf.getvalue()


def offer_result(session: zenoh.Session, keys: Keys, i: int, body: bytes, timeout: float) -> bool:
    """Answer queries for this peer's result until one was answered and has had time to leave,
    or ``timeout`` seconds; True if one was."""
    answered = threading.Event()
    key = result_key(keys, i)

    def on_query(query: zenoh.Query) -> None:  # replies at once: never blocks Zenoh's thread
        try:
            query.reply(key, body)
        except zenoh.ZError:
            return
        answered.set()

    queryable = session.declare_queryable(key, on_query)
    try:
        if not answered.wait(timeout):
            return False
        time.sleep(0.2)  # the reply leaves before the session closes
        return True
    finally:
        queryable.undeclare()
