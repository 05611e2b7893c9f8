"""The cloud server of Section 3C: registration, deep-state aggregation, and the run's clock.

Registration: collect every agent's loadings c_i, gamma_i and r_i, compute the team
structure's public parameters from them (common/structures: mu, alphabar, rbar and kappa_max
for the base model; per population or per feature aggregates for Section 4), publish them. Then
per step t: collect the live agents' states, compute the aggregate X_t = (1/n) sum_i c_i x_i'
(m rows) from their contributions in agent order (bit-identical to the in-process simulator),
broadcast it. Step t + 1 starts when every live agent has reported step t, or after
``step_timeout``: a straggler's last contribution is used and an event recorded. The work per
step is O(n m d_x).

Trust: a registration counts only on the key of the agent it names (the decoder checks that the
sender field equals the key's) and only once per phase: a repeat with the same content is a
retry (the parameters are sent again), a different one for a phase already registered, or one
for a phase the run has not reached, is dropped. In a secure run (``certs``: mutual TLS, and the
router's access control of deepteams.common.security) only agent i's certificate may put on
agent i's keys, so these checks bind each registration to an identity.

Permanent loss (``deepteams run --on-loss continue``; deepteams.broker.losses): the server
reads the supervisor's ``lost`` (its journal, RUN_DIR/state) whenever it waits (at least every
0.25 s) and removes an agent
lost for good from the earliest step it has not broadcast yet. That step starts a new phase
(common/structures: team_phases): new Params with the next epoch, n = the agents present and the
public parameters of their registrations; from then on the aggregate is theirs, (1/n) over them.
Its decisions go to its own journal first (the fact ``removed``), so a removal survives a
server restart. Epochs
count the phase starts, attack boundaries and removal steps together (one epoch per distinct
step); agents take the Params of their own attack phase (that of the Params' step).

``--out DIR`` of ``deepteams broker`` (``outputs``) also writes DIR/summary.json and
DIR/trajectory.npz from what the server received (deepteams.broker.outputs).
"""

from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from deepteams.broker.losses import (
    LostWatch,
    read_lost,
    read_removed,
    removal,
    write_removed,
)
from deepteams.broker.outputs import write_outputs
from deepteams.common.errors import ProtocolError, RunError, SolverError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.bus import Inbox, Outbox, make_config, open_session, send_report
from deepteams.common.runtime.journal import Journal, read_journal
from deepteams.common.runtime.journal_service import linger, serve_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import note_report
from deepteams.common.security import plain_endpoint, router_access_control, secure_config, tls_endpoint
from deepteams.common.security.certs import SERVER
from deepteams.common.structures import GlobalSolver, TeamStructure, structure_of
from deepteams.common.structures.core import TeamPhase, epoch_at, team_phases
from deepteams.common.wire import (
    CLOUD,
    Batch,
    BatchRegister,
    Control,
    Deep,
    Event,
    Keys,
    Params,
    Register,
    Report,
    State,
    decode,
    newer_report,
    packed,
    rows,
)

# The loss files' names and functions are re-exported: the supervisor and the fault log import
# them from here.
__all__ = ["BrokerOptions", "serve"]

MAX_DROP_REASONS = 64  # distinct reasons counted by name in the summary; the rest as "other"
LOSS_POLL_S = 0.25
REPEAT_MIN_S = 0.5  # at most one repeat of the last broadcast per this many seconds


@dataclass
class BrokerOptions:
    scenario: Scenario
    run: str
    listen: list[str]
    connect: list[str] = field(default_factory=list)
    step_timeout: float = 5.0
    register_timeout: float = 60.0
    period: float = 0.0  # real-time pacing: seconds per control step (0 = as fast as possible)
    out: Path | None = None
    progress_fd: int | None = None
    predicted: bool = False  # --mode predicted: registration and the first deep state only
    structure: TeamStructure | None = None  # built before fork; else from the scenario
    certs: Path | None = None  # mutual TLS as "server", and the router's access control
    outputs: bool = False  # also write out/summary.json and out/trajectory.npz (deepteams broker)
    report_wait: float = 3.0  # outputs: seconds to wait for the agents' closing Reports
    hold_s: float = 0.0  # > 0: after the run, keep the router open until SIGTERM (at most this long)
    say_failure: bool = False  # print why the run failed on stderr (deepteams broker: no one else does)
    method: str = "decomposed"  # the agents' gauge, for the global solution
    global_solver: str = "server"  # "server": solve the global problem once per step; "agents": they do
    groups: list[tuple[int, int]] = field(default_factory=list)  # batched groups (a, b): the ACL's identities
    check_partials: bool = True  # False only to show in a test what the check of a batch's partial stops




class _Stop(Exception):
    pass


class _Stopped(Exception):
    """Someone published the run's stop (ctl/stop) mid-run: the run ends, as 'stopped'."""


class Broker:
    """State of one broadcast run, driven by :func:`serve`."""

    def __init__(self, opts: BrokerOptions, session: zenoh.Session) -> None:
        self.opts = opts
        sc = opts.scenario
        self.sc = sc
        self.keys = Keys(opts.run)
        self.st = opts.structure if opts.structure is not None else structure_of(sc)
        self.shapes = self.st.shapes
        self.inbox = Inbox()
        self.out = Outbox(session, CLOUD)
        # Its journal (RUN_DIR/state/server.jnl): a restarted server continues its counts
        # and its removals from what its predecessors journaled in this run.
        self.journal = None
        if opts.out is not None:
            path = RunDir(opts.out).server
            self.journal = Journal(path, opts.run, fresh=False)
            self.out.persist(self.journal, resume=read_journal(path, opts.run))
        self.session = session
        self.regs: dict[int, Register] = {}
        self.alive: set[int] = set()
        self.gone: set[int] = set()
        self.dropped = 0
        self.drop_reasons: dict[str, int] = {}
        self.events: list[dict] = []
        self.stragglers = 0
        self.late = 0
        self.stopping = False
        self.params: Params | None = None
        self.global_solver: GlobalSolver | None = None  # the phase's global problem, if we solve it
        self.solve_ns = 0  # thread CPU of those solves
        self.global_failures = 0  # steps whose global problem the server could not solve
        self.last_deep: Deep | None = None  # the last broadcast, repeated for a rejoining agent
        self.repeat_due, self.next_repeat = False, 0.0  # a repeat asked for; when one may go out
        self.held: dict[tuple[int, int], State] = {}  # (step, agent) -> a state ahead of the clock
        self._held_steps: dict[int, list[int]] = {}  # agent -> the steps it has in held (hold_state)
        # Batched groups (agents/batch.py): first agent -> last, its registration, its last
        # partial aggregate and rows, and batches ahead of the clock (step, first agent).
        self.groups: dict[int, int] = {}
        self.group_regs: dict[int, BatchRegister] = {}
        self.partials: dict[int, np.ndarray] = {}
        self.group_rows: dict[int, np.ndarray] = {}
        self.held_batches: dict[tuple[int, int], Batch] = {}
        self.in_group = np.zeros(opts.scenario.n, dtype=bool)
        self.loadings = np.zeros((opts.scenario.n, self.st.m))  # each single agent's registered c
        self.group_C: dict[int, np.ndarray] = {}  # first agent -> the group's loadings (K, m)
        self.reg_epoch = np.full(opts.scenario.n, -1)  # each agent's registered phase
        self._report_ids: dict[int, tuple[int, int]] = {}  # sender -> its newest Report's (seq, stamp)
        self.stood_in = np.zeros(opts.scenario.n, dtype=bool)  # a contribution of the agent is known
        self.k0 = 0  # the first step of this server (> 0 after a restart)
        self.k = -1  # the step being collected (-1: registration)
        # Permanent losses: the removals decided so far (a restarted server reads them back).
        self.removed: dict[int, int] = read_removed(opts.out)
        self.phases: list[TeamPhase] = team_phases(sc, self.removed)
        self.present = tuple(i for i in range(sc.n) if i not in self.removed)  # the team now
        self.pending_lost: set[int] = set()  # declared lost during registration: removed at k0
        self.lost = LostWatch(opts.out)
        self.next_poll = 0.0
        n, T = sc.n, sc.T
        self.x = np.full((T, n, sc.d_x), np.nan)  # what the states said, for --out
        self.seen = np.zeros((T, n), dtype=bool)  # which of them came
        self._senders: dict[str, int] = {}  # a State's key -> its agent (parsed once)
        self.u = np.zeros((T, n, sc.d_u))
        self.reports: dict[int, Report] = {}
        self.max_slack = 0.0
        self.subs = [
            self.inbox.subscribe(session, self.keys.all_registers, "register"),
            self.inbox.subscribe(session, self.keys.all_states, "state"),
            self.inbox.subscribe(session, self.keys.all_group_registers, "register_group"),
            self.inbox.subscribe(session, self.keys.all_batches, "batch"),
            self.inbox.liveliness(session, self.keys.all_alive),
            self.inbox.subscribe(session, self.keys.ctl("stop"), "stop"),
        ]
        if opts.outputs or not opts.predicted:
            self.subs.append(self.inbox.subscribe(session, self.keys.all_reports,
                                                  "report"))
            self.subs.append(self.inbox.subscribe(session, self.keys.all_group_reports, "report"))

    # -- helpers
    def stamp(self) -> int:
        return time.time_ns()

    def event(self, kind: str, agent: int, text: str, step: int = -1) -> None:
        self.events.append({"kind": kind, "agent": agent, "text": text, "step": step})
        key = self.keys.event(CLOUD)
        self.out.put(key, Event(CLOUD, step, self.out.next_seq(key), self.stamp(),
                                                   kind=kind, agent=agent, text=text))

    def drop(self, exc: ProtocolError) -> None:
        self.dropped += 1
        reason = str(exc).split(":")[0][:60]
        if reason not in self.drop_reasons and len(self.drop_reasons) >= MAX_DROP_REASONS:
            reason = "other"  # reasons that name a sender's values: a flood of them stays bounded
        self.drop_reasons[reason] = self.drop_reasons.get(reason, 0) + 1

    def next_item(self, deadline: float, idle=None):
        """The next message before ``deadline`` (None when it passed); ``idle()`` is called at
        least every LOSS_POLL_S and, when it returns True, ("poke", "", b"") is returned."""
        while True:
            if self.stopping:
                raise _Stop
            self.repeat()  # a deferred one (rate-limited)
            now = time.monotonic()
            if idle is not None and now >= self.next_poll:
                self.next_poll = now + LOSS_POLL_S
                if idle():
                    return ("poke", "", b"")
            remaining = deadline - now
            if remaining <= 0:
                return None
            item = self.inbox.get(timeout=min(remaining, LOSS_POLL_S))
            if item is None or item[0] == "wake":
                continue
            if item[0] == "stop":
                try:
                    c = decode(item[2], None, expect=Control)
                except ProtocolError as exc:
                    self.drop(exc)
                    continue
                raise _Stopped(c.reason)
            return item

    def liveliness(self, tag: str, key: str, step: int) -> None:
        try:
            group = self.keys.group_of(key)
            i = self.keys.sender_of(key)
        except ProtocolError as exc:
            self.drop(exc)
            return
        if group is not None:
            ids = set(range(group[0], min(group[1], self.sc.n - 1) + 1))
            if tag == "alive":
                if ids & self.gone:
                    self.event("back", group[0], f"agents {group[0]}-{group[1]} are back (liveliness token "
                               "again)", step)
                self.alive |= ids
                self.gone -= ids
            elif ids & (self.alive | set(self.regs)):
                self.alive -= ids
                self.gone |= ids
                self.event("left", group[0], f"agents {group[0]}-{group[1]} left (liveliness token gone)",
                           step)
            return
        if tag == "alive":
            if i in self.gone:  # after a partition (or a restart): its return, beside its 'left'
                self.event("back", i, f"agent {i} is back (liveliness token again)", step)
            self.alive.add(i)
            self.gone.discard(i)
        elif i in self.alive or i in self.regs:
            self.alive.discard(i)
            self.gone.add(i)
            self.event("left", i, f"agent {i} left (liveliness token gone)", step)

    # -- permanent loss
    def remove(self, agents: set[int], k: int) -> bool:
        """Remove ``agents`` from step k on (the earliest step not broadcast): a new phase."""
        new = removal(self.sc, self.st, self.removed, self.present, agents, k)
        if not new:
            return False
        self.removed.update(new)
        self.phases = team_phases(self.sc, self.removed)
        self.present = tuple(i for i in self.present if i not in new)
        if self.opts.out is not None:  # first on disk: a restarted server keeps the decision
            write_removed(self.journal, self.removed)
        for i, step in new.items():
            self.event("removed", i, f"agent {i} lost for good: removed from the team from step "
                       f"{step}, n = {len(self.present)} (epoch {epoch_at(self.phases, step).epoch})",
                       step)
        return True

    def check_lost(self) -> bool:
        """Poll the supervisor's ``lost``; True when agents were removed from the current step."""
        news = self.lost.news(self.removed)
        return self.remove(news, self.k) if news else False

    def note_lost(self) -> bool:
        """Registration: agents declared lost are not waited for (removed at the first step)."""
        news = self.lost.news(self.removed)
        self.pending_lost |= news
        return bool(news)

    # -- phases
    def register_all(self) -> Params:
        deadline = time.monotonic() + self.opts.register_timeout
        # The agents still to register, kept up to date per message: recomputing it from the
        # whole team for every message was O(n) each, so that 10^4 agents' registrations (and
        # their retries) took longer than the retry period and registration never ended.
        missing = set(self.present) - self.pending_lost - set(self.regs)
        while missing:
            item = self.next_item(deadline, self.note_lost)
            if item is None:
                raise RunError(f"registration timed out after {self.opts.register_timeout:g} s: "
                               f"{len(missing)} agents missing (first: {sorted(missing)[:5]})")
            tag, key, payload = item
            if tag == "poke":  # the supervisor declared agents lost: they need not register
                missing = set(self.present) - self.pending_lost - set(self.regs)
                continue
            if tag in ("alive", "gone"):
                self.liveliness(tag, key, -1)
                continue
            if tag == "state":  # a restarted server: the agents repeat their last two states
                st = self.on_state(key, payload)
                if st is not None:
                    self.hold_state(st)
                continue
            if tag == "batch":
                bt = self.on_batch(key, payload)
                if bt is not None:
                    self.hold_batch(bt)
                continue
            if tag == "register_group":
                got = self.on_register_group(key, payload)
                if got is not None:
                    missing -= set(range(got[0], got[1] + 1))
                continue
            if tag != "register":
                continue
            i = self.on_register(key, payload)
            if i is not None and i in self.regs:
                missing.discard(i)
        self.alive |= set(self.regs) - self.gone
        # A fresh run registers at step -1; after a restart of this server the agents register
        # with the step they are at, and the run resumes at the earliest of them.
        lost = self.pending_lost | read_lost(self.opts.out)
        # An agent at -1 (not yet resumed, or killed before its first state) is not where the
        # team is: the earliest step of those that are says it.
        steps = [self.regs[i].step for i in self.present if i not in lost]
        k0 = min((k for k in steps if k >= 0), default=0)
        if self.journal is not None:
            # No agent is past what this server's predecessors broadcast (journaled before it
            # went out; none in a fresh run): a registration's step beyond it is no one's.
            k0 = min(k0, self.out.per_key.get(self.keys.deep, (0,))[0])
        self.k0 = k0
        if self.k0 > 0:
            self.event("resumed", -1, f"cloud server restarted: resuming at step {self.k0}", self.k0)
        self.remove(lost - set(self.removed), self.k0)  # lost before the first step of this server
        return self.publish_params(self.k0)

    def publish_params(self, step: int) -> Params:
        """The structure's public parameters of the phase in force at ``step``, from the latest
        registrations of the agents present, in agent order."""
        ph = epoch_at(self.phases, step)
        idx, n = ph.present, len(ph.present)
        C = np.array([self.regs[i].c for i in idx]).reshape(n, self.st.m)
        gamma = np.array([self.regs[i].gamma for i in idx])
        r = np.array([self.regs[i].r for i in idx])
        try:
            with np.errstate(all="ignore"):
                public = self.st.public(C, gamma, r)
            if not np.isfinite(public).all():
                raise ArithmeticError("they are not all finite")
            self.global_solver = None
            if self.opts.global_solver == "server" and not self.opts.predicted:
                # Any member's law holds the team's global problem: solve it here, once per step.
                member = self.st.member(idx[0], self.sc.phase_index(step))
                self.global_solver = self.st.global_solver(public, member, method=self.opts.method, n=n)
        except (SolverError, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            # Registered values no team problem takes (loadings of 1e200, references of 1e30):
            # the run cannot go on, and ends as failed with its summary, not with a traceback.
            span = {name: float(np.max(np.abs(v))) for name, v in (("c", C), ("gamma", gamma), ("r", r))}
            raise RunError(f"the public parameters of phase {ph.epoch} cannot be computed from the "
                           f"registrations ({type(exc).__name__}: {exc}); largest |c|, |gamma|, |r| "
                           f"registered: {span['c']:.3g}, {span['gamma']:.3g}, {span['r']:.3g}") from exc
        self.params = Params(CLOUD, step, self.out.next_seq(self.keys.params), self.stamp(), n=n,
                             epoch=ph.epoch, public=tuple(public),
                             solver=self.opts.method if self.global_solver is not None else "")
        self.out.put(self.keys.params, self.params)
        if ph.epoch:
            described = ", ".join(f"{k} = {v:.6g}" for k, v in self.st.describe_public(public).items()
                                  if isinstance(v, float))
            self.event("reregistered", -1, f"phase {ph.epoch} from step {step} (n = {n}): {described}",
                       step)
        return self.params

    def on_register(self, key: str, payload: bytes) -> int | None:
        """A registration; the sender's id, or None when it was dropped as malformed."""
        try:
            i = self.keys.sender_of(key)
            reg = decode(payload, self.shapes, expect=Register, sender=i)
            if not 0 <= i < self.sc.n:
                raise ProtocolError(f"agent id {i} outside 0..{self.sc.n - 1}")
            self.st.check_member(i, np.array(reg.c), reg.gamma)
            now = self.sc.phase_index(max(self.k, reg.step, 0))  # a restarted server: their step
            if not 0 <= reg.epoch <= now:
                raise ProtocolError(f"registration for phase {reg.epoch}: the run is in phase {now}")
            if i in self.removed:
                raise ProtocolError(f"registration: agent {i} was removed from the team (lost)")
        except ProtocolError as exc:
            self.drop(exc)
            return None
        if self.in_group[i]:
            self.drop(ProtocolError(f"registration: agent {i} is registered in a group"))
            return None
        prev = self.regs.get(i)
        if prev is not None and reg.epoch < prev.epoch:
            return i  # a stale retry of an earlier phase
        if prev is not None and reg.epoch == prev.epoch:
            if _without_pid(reg) != _without_pid(prev):  # once per phase: the first one stands
                self.drop(ProtocolError(f"registration: a second, different one of agent {i} "
                                        f"for phase {reg.epoch}"))
                return i
            if reg.pid != prev.pid:  # the same agent in a new process: it was restarted
                self.regs[i] = reg
                self.loadings[i] = reg.c
                self.event("rejoined", i, f"agent {i} rejoined (pid {reg.pid}, was {prev.pid})",
                           max(self.k, -1))
        else:
            self.regs[i] = reg
            self.loadings[i] = reg.c
            self.reg_epoch[i] = reg.epoch
            if prev is None:
                self.event("joined", i, f"agent {i} registered (pid {reg.pid})")
                return i
        # (Register.epoch is the agent's attack phase; the Params' is that of its step.)
        if self.params is not None and reg.epoch == self.sc.phase_index(max(self.params.step, 0)):
            # It missed the broadcast: repeat it (a new sequence number on the same key), and the
            # last aggregate, which a restarted agent may be waiting for.
            self.repeat_due = True
            self.repeat()
        return i

    def group_key(self, key: str) -> tuple[int, int]:
        """(a, b) of a group's key of this run; ProtocolError for any other key."""
        group = self.keys.group_of(key)
        if group is None:
            raise ProtocolError(f"key {key!r} is not a group's")
        if group[1] >= self.sc.n:
            raise ProtocolError(f"agents {group[0]}-{group[1]} outside 0..{self.sc.n - 1}")
        return group

    def on_register_group(self, key: str, payload: bytes) -> tuple[int, int] | None:
        """A batched group's registration (agents/batch.py): each of its agents' Register, with
        the checks of :meth:`on_register`; (a, b), or None when it was dropped."""
        m = self.st.m
        try:
            a, b = self.group_key(key)
            K = b - a + 1
            reg = decode(payload, self.shapes, expect=BatchRegister, sender=a)
            if reg.count != K:
                raise ProtocolError(f"group registration: count {reg.count} for the {K} agents {a}-{b}")
            alpha = packed(reg.alpha, K, 1, "alpha")[:, 0]
            C = packed(reg.c, K, m, "c")
            gamma = packed(reg.gamma, K, 1, "gamma")[:, 0]
            r = packed(reg.r, K, self.sc.d_x, "r")
            for j in range(K):
                self.st.check_member(a + j, C[j], float(gamma[j]))
            now = self.sc.phase_index(max(self.k, reg.step, 0))
            if not 0 <= reg.epoch <= now:
                raise ProtocolError(f"registration for phase {reg.epoch}: the run is in phase {now}")
            if any(i in self.removed for i in range(a, b + 1)):
                raise ProtocolError(f"registration: agents {a}-{b} include one removed from the team")
            if self.groups.get(a, b) != b or (a not in self.groups and self.in_group[a:b + 1].any()) \
                    or any(i in self.regs for i in range(a, b + 1) if not self.in_group[i]):
                raise ProtocolError(f"registration: agents {a}-{b} overlap another registration")
        except ProtocolError as exc:
            self.drop(exc)
            return None
        prev = self.group_regs.get(a)
        if prev is not None and reg.epoch < prev.epoch:
            return a, b
        if prev is not None and reg.epoch == prev.epoch:
            if _group_body(reg) != _group_body(prev):
                self.drop(ProtocolError(f"registration: a second, different one of agents {a}-{b} "
                                        f"for phase {reg.epoch}"))
                return a, b
            if reg.pid != prev.pid:
                self.event("rejoined", a, f"agents {a}-{b} rejoined (pid {reg.pid}, was {prev.pid})",
                           max(self.k, -1))
        self.group_regs[a] = reg
        if prev is None or reg.epoch != prev.epoch or reg.pid != prev.pid:
            self.groups[a] = b
            self.in_group[a:b + 1] = True
            self.group_C[a] = C.copy()
            self.reg_epoch[a:b + 1] = reg.epoch
            for j in range(K):
                self.regs[a + j] = Register(a + j, reg.step, reg.seq, reg.stamp_ns, alpha=float(alpha[j]),
                                            c=tuple(C[j].tolist()), gamma=float(gamma[j]),
                                            r=tuple(r[j].tolist()), pid=reg.pid, epoch=reg.epoch)
        if prev is None:
            self.event("joined", a, f"agents {a}-{b} registered as a group (pid {reg.pid})")
            return a, b
        if self.params is not None and reg.epoch == self.sc.phase_index(max(self.params.step, 0)):
            self.repeat_due = True
            self.repeat()
        return a, b

    def on_batch(self, key: str, payload: bytes) -> Batch | None:
        """A well-formed Batch on a group's key, else None (dropped); its group's registration
        and its partial are checked, and its rows kept for --out, by :meth:`take_batch`. (A
        group's batches may come before its registration: a restarted server's subscriptions
        reach the group's publishers one key at a time.)"""
        sc = self.sc
        try:
            a, b = self.group_key(key)
            K = b - a + 1
            bt = decode(payload, self.shapes, expect=Batch, sender=a)
            if bt.count != K:
                raise ProtocolError(f"batch: count {bt.count} for the {K} agents {a}-{b}")
            if bt.step < 0:
                raise ProtocolError(f"batch of a negative step: step {bt.step}")
            packed(bt.x, K, sc.d_x, "x")
            packed(bt.u_prev, K, sc.d_u, "u_prev")
            rows(bt.partial, self.st.m, sc.d_x, "partial")
        except ProtocolError as exc:
            self.drop(exc)
            return None
        self.max_slack = max(self.max_slack, bt.slack)
        return bt

    def take_batch(self, bt: Batch, have: np.ndarray | None = None, stand_in: bool = False) -> str:
        """Group bt.sender's batch: "held" while the group's registration of the batch's phase
        has not come (its loadings, to check the partial with, are new then), "dropped" when its
        partial aggregate is not the sum of its rows' contributions under those loadings (a
        wrong one is refused, not summed), else "taken": its rows kept for --out and, with
        ``have`` (the step being collected), its partial and rows count, or with ``stand_in``
        (an earlier step's, the group straggling) they stand in for the group's until its batch
        of the step comes; "stale" for a repeat of a step before the group's latest loadings (no
        longer checkable, not used)."""
        sc, a = self.sc, bt.sender
        b = a + bt.count - 1
        if self.groups.get(a) != b:  # not (yet) registered as this group: it may register now
            return "held"
        phase = sc.phase_index(max(bt.step, 0))
        if int(self.reg_epoch[a]) < phase:
            return "held"
        if int(self.reg_epoch[a]) > phase:  # a repeat from before the group's new loadings
            return "stale"
        K = b - a + 1
        x = packed(bt.x, K, sc.d_x, "x")
        P = rows(bt.partial, self.st.m, sc.d_x, "partial")
        if self.opts.check_partials:
            # The group's sum sum_i c_i x_i' (m, d_x), to rounding (another machine's numpy may
            # add in another order), the tolerance scaled by sum_i |c_i| |x_i|'. Rows whose
            # sum overflows (each finite) cannot be checked: with an infinite tolerance any
            # partial would pass.
            C = self.group_C[a]
            own = self.st.partial(C, x)  # as the group sums it: the same bits from an honest one
            scale = np.abs(C).T @ np.abs(x)
            near = np.abs(own - P) <= 1e-9 * (1.0 + scale)  # NaN: not near
            if not (near.all() and np.isfinite(scale).all()):
                self.drop(ProtocolError("partial aggregate not the sum of its rows' contributions: "
                                        f"agents {a}-{b}, step {bt.step}"))
                return "dropped"
            # What is summed is the rows' own partial: beside rows whose contributions cancel
            # (+-1e300) the tolerance is huge, and any partial would pass it.
            P = own
        if 0 <= bt.step < sc.T:
            seen = self.seen[bt.step, a:b + 1]
            if not seen.any():  # the usual case: the group's first batch of this step
                self.x[bt.step, a:b + 1] = x
                if bt.step > 0:
                    self.u[bt.step - 1, a:b + 1] = packed(bt.u_prev, K, sc.d_u, "u_prev")
            else:
                new = ~seen
                self.x[bt.step, a:b + 1][new] = x[new]
                if bt.step > 0:
                    self.u[bt.step - 1, a:b + 1][new] = packed(bt.u_prev, K, sc.d_u, "u_prev")[new]
            seen[:] = True
        if have is not None or stand_in:
            self.partials[a] = P
            self.group_rows[a] = x
        if have is not None:
            have[a:b + 1] = True
        return "taken"

    HELD_STEPS = 2  # batches kept per group for steps not collected yet (a rejoin repeats two)

    def hold_state(self, st: State) -> None:
        """Keep a State for a later step: at most HELD_STEPS steps per agent, the latest, and
        none past the run's last step (so no sender can fill the server's memory: 300000 States
        for steps >= T were all kept, 294 MiB)."""
        if st.step >= self.sc.T:
            self.drop(ProtocolError(f"state past the run's last step: step {st.step}, the run ends at "
                                    f"{self.sc.T - 1}"))
            return
        i = st.sender
        self.held[(st.step, i)] = st
        mine = [j for j in self._held_steps.get(i, ()) if (j, i) in self.held and j != st.step]
        mine.append(st.step)
        mine.sort()
        for j in mine[:-self.HELD_STEPS]:
            del self.held[(j, i)]
        self._held_steps[i] = mine[-self.HELD_STEPS:]

    def hold_batch(self, bt: Batch) -> None:
        """Keep a batch for a later step (or a later registration): at most HELD_STEPS steps per
        group, the latest (so no sender can fill the server's memory)."""
        self.held_batches[(bt.step, bt.sender)] = bt
        mine = sorted(j for j, a in self.held_batches if a == bt.sender)
        for j in mine[:-self.HELD_STEPS]:
            del self.held_batches[(j, bt.sender)]

    def take_held(self, k: int, have: np.ndarray) -> None:
        """The held batches of step k that can be taken now; earlier steps' (a restarted
        server's, which its groups repeat) stand in for a group that straggles (they were
        dropped unused: zeros were summed for it), the latest one, in step order."""
        for (j, a), bt in sorted(self.held_batches.items()):
            if j < k:
                self.take_batch(bt, stand_in=True)
            if j < k or (j == k and self.take_batch(bt, have) != "held"):
                del self.held_batches[(j, a)]

    def present_index(self) -> np.ndarray:
        """The agents present as an index array (made again only when the team changes)."""
        cached = getattr(self, "_present_index", None)
        if cached is None or cached[0] is not self.present:
            cached = self._present_index = (self.present, np.asarray(self.present, dtype=int))
        return cached[1]

    def last_state(self, contrib: np.ndarray, st: State) -> None:
        """A single agent's State of an earlier step, as its contribution while it straggles:
        c_i x_i' of its state (check_contributions checks only the step's own). A restarted
        server had zeros for it (the agents repeat their last States to it, which came late or
        were held, and were dropped unused), and the step's event said its last state was used."""
        i = st.sender
        # Loadings of the State's own phase only (an attack phase changes c_i: a State of the
        # step before its boundary keeps the contribution it stood in with).
        if not self.in_group[i] and 0 <= st.step < self.sc.T \
                and self.sc.phase_index(st.step) == self.reg_epoch[i]:
            contrib[i] = self.loadings[i][:, None] * np.asarray(st.x, dtype=float)[None, :]
            self.stood_in[i] = True

    def check_contributions(self, k: int, contrib: np.ndarray, have: np.ndarray, phase: int) -> None:
        """Each single agent's contribution of step k is c_i x_i' of its registered loadings and
        its reported state (one product an entry: the same bits on any machine); one that is
        not (its true state beside a contribution ten times it, say) is dropped, named, and its
        state's product summed instead, as a group's partial is replaced by its rows' sum."""
        sc = self.sc
        if not 0 <= k < sc.T:
            return
        rows = have & ~self.in_group & (self.reg_epoch == phase) & self.seen[k]
        if not rows.any():
            return
        want = self.loadings[rows][:, :, None] * self.x[k][rows][:, None, :]
        bad = (contrib[rows] != want).any(axis=(1, 2))
        if bad.any():
            for i in np.flatnonzero(rows)[bad]:
                self.drop(ProtocolError(f"contribution not c_i x_i' of its state: agent {int(i)}, step {k}"))
            contrib[rows] = want

    def aggregate(self, contrib: np.ndarray, present: list[int]) -> np.ndarray:
        """X of the agents present: their contributions summed in agent order, bit for bit
        the in-process simulator's; with batched groups, the singles' contributions plus each
        group's partial (a group with agents removed: the present ones' rows)."""
        n = self.sc.n
        if not self.groups:
            return self.st.aggregate(contrib if len(present) == n else contrib[present])
        pres = np.zeros(n, dtype=bool)
        pres[self.present_index()] = True
        singles = pres & ~self.in_group
        total = contrib[singles].sum(axis=0) if singles.any() else np.zeros(contrib.shape[1:])
        for a, b in sorted(self.groups.items()):
            sub = pres[a:b + 1]
            if sub.all() and a in self.partials:
                total = total + self.partials[a]
            elif sub.any() and a in self.group_rows:
                total = total + self.st.partial(self.group_C[a][sub], self.group_rows[a][sub])
        return total / len(present)

    def repeat(self) -> None:
        """The repeat a re-registration asked for, at most every REPEAT_MIN_S: one repeat serves
        every agent that asked (a broadcast), so many rejoining at once cost one, not many."""
        now = time.monotonic()
        if not self.repeat_due or now < self.next_repeat or self.params is None:
            return
        self.repeat_due, self.next_repeat = False, now + REPEAT_MIN_S
        self.params = Params(**{**self.params.__dict__, "seq": self.out.next_seq(self.keys.params)})
        self.out.put(self.keys.params, self.params)
        if self.last_deep is not None:
            self.last_deep = Deep(**{**self.last_deep.__dict__, "seq": self.out.next_seq(self.keys.deep)})
            self.out.put(self.keys.deep, self.last_deep)

    def on_state(self, key: str, payload: bytes) -> State | None:
        """A valid State of this run (its x and u_prev kept for --out), else None (dropped)."""
        n, T = self.sc.n, self.sc.T
        try:
            i = self._senders.get(key)
            if i is None:  # the first State on this key (the key's parse, once per agent)
                i = self.keys.sender_of(key)
                if not 0 <= i < n or key != self.keys.state(i):
                    raise ProtocolError(f"agent id {i} outside 0..{n - 1}")
                self._senders[key] = i
            # The decoder checks the contribution's m rows of d_x (Shapes.m of this run).
            st = decode(payload, self.shapes, expect=State, sender=i)
            if st.step < 0:  # a State is of a step 0..T-1 (past T: hold_state says so)
                raise ProtocolError(f"state of a negative step: step {st.step}")
        except ProtocolError as exc:
            self.drop(exc)
            return None
        if st.slack > self.max_slack:
            self.max_slack = st.slack
        k = st.step
        if 0 <= k < T and not self.seen[k, i]:
            self.seen[k, i] = True
            self.x[k, i] = st.x
            if k > 0:
                self.u[k - 1, i] = st.u_prev
        return st

    def on_report(self, key: str, payload: bytes) -> range | None:
        """A closing Report; the ids of its sender (a group's: all of them), or None when it was
        dropped as malformed."""
        try:
            group = self.keys.group_of(key)
            i = self.keys.sender_of(key)
            rep = decode(payload, None, expect=Report, sender=i)
            if not 0 <= i < self.sc.n:
                raise ProtocolError(f"agent id {i} outside 0..{self.sc.n - 1}")
            if group is not None and self.groups.get(group[0]) != group[1]:
                raise ProtocolError(f"a report of agents {group[0]}-{group[1]}, not a registered group")
        except ProtocolError as exc:
            self.drop(exc)
            return None
        ids = range(i, i + 1) if group is None else range(group[0], group[1] + 1)
        if newer_report(rep, self._report_ids):  # a restart's Report counts its predecessor's too
            for j in ids:
                self.reports[j] = rep
        return ids

    def wait_reports(self, timeout: float) -> None:
        """The closing Reports of the agents that took part (bounded by ``timeout``)."""
        deadline = time.monotonic() + timeout
        # The Reports still due, kept per message (not recomputed from the team each time).
        missing = set(self.regs) - self.gone - set(self.removed) - set(self.reports)
        while missing:
            try:
                item = self.next_item(deadline)
            except _Stopped:  # its own closing stop comes back too
                continue
            except _Stop:
                return
            if item is None:
                return
            tag, key, payload = item
            if tag == "report":
                ids = self.on_report(key, payload)
                if ids is not None:
                    missing.difference_update(ids)
            elif tag == "register":  # a restarted agent (predicted mode: the run goes on)
                self.on_register(key, payload)
            elif tag == "register_group":
                self.on_register_group(key, payload)
            elif tag == "gone":
                self.liveliness(tag, key, self.sc.T)
                missing = set(self.regs) - self.gone - set(self.removed) - set(self.reports)

    def hold(self, timeout: float) -> None:
        """Keep this router open after the run until SIGINT/SIGTERM, at most ``timeout`` s.

        The agents and the recorder are clients of this router: an agent's closing Report sent
        after :meth:`wait_reports` gave up (1000 agent processes on 2 cores: some get no CPU
        for seconds), or what is still queued for the recorder (it lags the run by seconds),
        never reaches the recording once the router has closed. So ``deepteams run`` waits for
        every agent to exit, stops the recorder, and then this server (agents/supervisor.py).
        Late Reports still count here; nothing is published."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                item = self.next_item(deadline)
            except _Stopped:  # its own closing stop, or someone's: the run is over anyway
                continue
            except _Stop:  # the supervisor: the recorder has finished its file
                return
            if item is None:
                return
            tag, key, payload = item
            if tag == "report":
                self.on_report(key, payload)

    def run_steps(self) -> dict:
        sc = self.sc
        n, T = sc.n, sc.T
        m, d = self.st.m, sc.d_x
        contrib = np.zeros((n, m, d))
        have = np.zeros(n, dtype=bool)
        step_wall = []
        t_first = time.monotonic()
        for k in range(self.k0, T):
            self.k = k
            t_step = time.monotonic()
            phase = sc.phase_index(k)  # the scenario's attack phase: the registrations' epoch
            waited = self.opts.step_timeout if k > 0 else self.opts.register_timeout
            deadline = t_step + waited
            have[:] = False
            for (j, i), st in sorted(self.held.items()):
                if j == k:
                    contrib[i] = rows(st.contrib, m, d, "contrib")
                    have[i] = True
                elif j < k:  # in step order: the latest earlier one stands in
                    self.last_state(contrib, st)
                if j <= k:
                    del self.held[(j, i)]
            self.take_held(k, have)
            self.check_lost()
            got = int(have.sum())  # kept per message (a sum per message was a tenth of the server's CPU)
            # Every agent present, also one whose process died: its restart resumes where it
            # was, and waiting for it (up to the step timeout) keeps the run exact. An agent the
            # supervisor declares lost for good is removed from this step on (check_lost).
            # (The full check is O(n): run it only when the count of states says it may pass,
            # not on every message, which made a step O(n^2): 10^4 agents, ~1 min a step.)
            while got < len(self.present) or \
                    not _all_in(have, self.reg_epoch, self.present_index(), phase):
                item = self.next_item(deadline, self.check_lost)
                if item is None:
                    break
                tag, key, payload = item
                if tag in ("alive", "gone"):
                    self.liveliness(tag, key, k)
                elif tag == "register":
                    self.on_register(key, payload)
                elif tag == "register_group":
                    if self.on_register_group(key, payload) is not None:
                        self.take_held(k, have)  # a batch that waited for its new loadings
                        got = int(have.sum())
                elif tag == "report":
                    self.on_report(key, payload)
                elif tag == "batch":
                    bt = self.on_batch(key, payload)
                    if bt is None:
                        continue
                    if bt.step > k or (bt.step == k and self.take_batch(bt, have) == "held"):
                        self.hold_batch(bt)
                    elif bt.step < k:  # its rows, for --out; the step before's stands in
                        self.take_batch(bt, stand_in=bt.step == k - 1 and not have[bt.sender])
                        self.late += 1
                    got = int(have.sum())
                elif tag == "state":
                    st = self.on_state(key, payload)
                    if st is None:
                        continue
                    i = st.sender
                    if st.step == k:
                        contrib[i].reshape(-1)[:] = st.contrib  # m rows c_i x_i', checked by decode
                        if not have[i]:
                            have[i] = True
                            got += 1
                    elif st.step > k:
                        self.hold_state(st)
                    else:
                        self.late += 1
                        if st.step == k - 1 and not have[i]:  # newer than what stands in for it
                            self.last_state(contrib, st)
            present = list(self.present)
            assert self.params is not None
            if epoch_at(self.phases, k).epoch != self.params.epoch:  # new factors or a loss
                stale = [i for i in sorted(self.alive) if i in present and self.regs[i].epoch < phase]
                for i in stale:
                    self.event("straggled", i, f"agent {i} did not re-register for step {k}; "
                               "its previous factors are used", k)
                self.publish_params(k)
            idx = self.present_index()
            missing = idx[~have[idx]].tolist()  # vectorized: a list over 10^4 agents was 1 ms a step
            if missing:
                self.stragglers += len(missing)
                told: set[int] = set()
                for i in missing:
                    if not self.in_group[i]:
                        used = "its last state is used" if self.stood_in[i] else \
                            "no earlier state of it is known here: it counts as zero"
                        self.event("straggled", i, f"agent {i} did not report step {k} within "
                                   f"{waited:g} s; {used}", k)
                        continue
                    a = max(g for g in self.groups if g <= i)
                    if a not in told:  # one event per group
                        told.add(a)
                        used = "their last states are used" if a in self.partials else \
                            "no earlier states of theirs are known here: they count as zero"
                        self.event("straggled", a, f"agents {a}-{self.groups[a]} did not report step {k} "
                                   f"within {waited:g} s; {used}", k)
            self.stood_in |= have  # a contribution of theirs is in contrib from now on
            if self.opts.period > 0:  # step k0 + j goes out j periods after this server's first
                due = t_first + (k - self.k0) * self.opts.period
                while (wait := due - time.monotonic()) > 0:
                    if self.stopping:  # a signal: not after the rest of the period
                        raise _Stop
                    time.sleep(min(wait, LOSS_POLL_S))
            self.check_contributions(k, contrib, have, phase)
            X = self.aggregate(contrib, present)
            glob: tuple[float, ...] = ()
            if self.global_solver is not None:
                t_solve = time.thread_time_ns()
                try:
                    glob = tuple(self.global_solver.solution(k, X).tolist())
                except (SolverError, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
                    # An aggregate the global problem cannot take (a State of 1e20, say): the
                    # deep state goes out without a solution, each agent solves (or fails) alone.
                    self.global_failures += 1
                    self.event("global_failed", -1, f"the global problem of step {k} was not "
                               f"solved ({type(exc).__name__}: {exc}); broadcast without its solution", k)
                self.solve_ns += time.thread_time_ns() - t_solve
            self.last_deep = Deep(
                CLOUD, k, self.out.next_seq(self.keys.deep), self.stamp(),
                xbar=tuple(self.st.deep_state(X)), X=tuple(X.reshape(-1)), s=tuple(sc.s[k]),
                live=len(self.alive - set(self.removed)), glob=glob)
            self.out.put(self.keys.deep, self.last_deep)
            step_wall.append(time.monotonic() - t_step)
            if self.opts.predicted:
                break  # the agents predict the deep state from here on
            if self.opts.progress_fd is not None:
                try:
                    os.write(self.opts.progress_fd, b"s")
                except OSError:
                    self.opts.progress_fd = None
        t_last = time.monotonic()
        return {"stepping_s": t_last - t_first, "step_wall_median_s": float(np.median(step_wall)),
                "step_wall_first_s": step_wall[0] if step_wall else None,
                "step_wall_max_s": max(step_wall, default=None)}


def _all_in(have: np.ndarray, epochs: np.ndarray, present: np.ndarray, phase: int) -> bool:
    """Every agent present has reported this step, registered for its phase."""
    return bool((have[present] & (epochs[present] >= phase)).all())


def _group_body(reg: BatchRegister) -> tuple:
    return (reg.count, reg.alpha.tobytes(), reg.c.tobytes(), reg.gamma.tobytes(), reg.r.tobytes(), reg.epoch)


def _without_pid(reg: Register) -> dict:
    body = reg.body()
    body.pop("pid")
    return body


def _write(journal: Journal | None, summary: dict) -> None:
    """The server's summary, the fact ``report`` of its journal (in the run's summary.json as
    ``server``)."""
    if journal is not None:
        note_report(journal, summary)


def server_config(opts: BrokerOptions) -> zenoh.Config:
    """The server's Zenoh config: a router on ``listen`` or a client of ``connect``; with
    ``certs``, mutual TLS as ``server`` and (as a router) default-deny access control per role."""
    mode = "client" if opts.connect else "router"
    endpoints = opts.connect or opts.listen
    for ep in endpoints:
        if opts.certs is None:
            plain_endpoint(ep, "--connect" if opts.connect else "--listen")
        else:
            tls_endpoint(ep, "--connect" if opts.connect else "--listen", strict=True)
    conf = make_config(mode, listen=[] if opts.connect else opts.listen, connect=opts.connect)
    if opts.certs is not None:
        acl = None if opts.connect else router_access_control(opts.run, opts.scenario.n, groups=opts.groups)
        secure_config(conf, opts.certs, SERVER, acl)
    return conf


def serve(opts: BrokerOptions) -> int:
    """Run the cloud server until the run ends; returns the exit code."""
    conf = server_config(opts)
    summary: dict = {"status": "starting", "run": opts.run}
    code = 0
    t_open = time.time()
    cpu0 = time.process_time()
    with open_session(conf, "cloud server") as session:
        broker = Broker(opts, session)
        # deepteams broker (across hosts): its journal served to a recorder anywhere, and the
        # router kept up while one is there, so it can ask the agents' journals (their hosts').
        service = serve_journal(session, broker.keys, None, broker.journal) \
            if opts.outputs and broker.journal is not None else None
        if opts.progress_fd is not None:
            os.write(opts.progress_fd, b"R")  # listening: agents may connect now

        def on_signal(signum, _frame) -> None:
            broker.stopping = True
            broker.inbox.wake()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        try:
            broker.register_all()
            summary["registered_at"] = time.time()
            summary.update(broker.run_steps())
            summary["status"] = "finished"
            stop_reason = "finished"
        except _Stop:
            summary["status"] = "interrupted"
            stop_reason = "interrupted"
            code = 3
        except _Stopped as exc:
            summary["status"] = "stopped"
            summary["error"] = f"stopped by a ctl/stop message: {exc}"
            stop_reason = f"stopped: {exc}"
        except RunError as exc:
            summary["status"] = "failed"
            summary["error"] = str(exc)
            stop_reason = f"failed: {exc}"
            code = 1
            if opts.say_failure:
                print(f"deepteams broker: the run failed: {exc}", file=sys.stderr, flush=True)
        stop_key = broker.keys.ctl("stop")
        if not (opts.predicted and stop_reason == "finished"):
            broker.out.put(stop_key, Control(CLOUD, -1, broker.out.next_seq(stop_key),
                                             time.time_ns(), reason=stop_reason))
        send_report(broker.out, broker.keys.report(CLOUD), CLOUD, -1)
        t_reports = time.monotonic()
        if opts.outputs or not opts.predicted:
            # This router is the agents' only way out: close it only once their closing Reports
            # say the last broadcast and the stop reached them (bounded).
            broker.wait_reports(opts.report_wait)
        summary["reports_wait_s"] = time.monotonic() - t_reports
        if service is not None:
            summary["recorder_wait_s"] = linger(session, broker.keys)
            service.undeclare()
        if opts.hold_s > 0 and summary["status"] in ("finished", "stopped"):
            if opts.progress_fd is not None:  # b"E": the run is over, this router stays open
                try:
                    os.write(opts.progress_fd, b"E")
                except OSError:
                    pass
            t_hold = time.monotonic()
            broker.hold(opts.hold_s)
            summary["held_s"] = time.monotonic() - t_hold
        else:
            time.sleep(0.2)  # let the stop message and the report leave before the session closes
        summary["reports"] = {"received": len(broker.reports),
                              "registered": len(set(broker.regs) - set(broker.removed))}
        summary.update({
            "dropped": broker.dropped, "drop_reasons": broker.drop_reasons,
            "stragglers": broker.stragglers, "late": broker.late, "events": broker.events,
            "gone": sorted(broker.gone), **broker.out.counters(),
            "removed": {str(i): k for i, k in sorted(broker.removed.items())},
            "global_solver": "server" if broker.global_solver is not None else "agents",
            "global_solve_ns": broker.solve_ns, "global_failures": broker.global_failures,
        })
        # The process's CPU (every thread: Zenoh's too), per agent and step served.
        cpu = time.process_time() - cpu0
        steps = max(broker.k - broker.k0 + 1, 0) if broker.k >= 0 else 0
        summary["cpu_s"] = cpu
        summary["cpu_per_agent_step_us"] = cpu * 1e6 / (steps * len(broker.present)) \
            if steps and broker.present else None
        if broker.params is not None:
            summary["params"] = broker.st.describe_public(np.array(broker.params.public))
        # Written before the session closes: a router with thousands of declarations may take
        # minutes to close (common.bus.open_session bounds the wait), and nothing is lost then.
        _write(broker.journal, summary)
        if opts.outputs and opts.out is not None:
            write_outputs(opts.out, opts.scenario, broker.st, summary, run=opts.run,
                          predicted=opts.predicted, endpoint=(opts.connect or opts.listen or [""])[0],
                          secure=opts.certs is not None, x=broker.x, u=broker.u, removed=broker.removed,
                          reports=broker.reports, max_slack=broker.max_slack, t_open=t_open)
    return code

