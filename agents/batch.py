"""A batched group: K agents stepped together in one process, one message per step.

``--agents-per-process K`` in broadcast mode: the group's agents a..b act on each broadcast
aggregate with the vectorized law of the in-process simulator (common/control/local_team.py:
row j is what agent a + j's own process computes, to the last bit), advance their plants
together, and publish ONE :class:`~deepteams.common.wire.Batch` on ``group/<a>-<b>/batch``: their
states and actions as packed float64 rows, and the group's partial aggregate (the sum of its
agents' contributions c_i x_i', in agent order), which the cloud server checks against the rows
and sums. The group registers once (a :class:`~deepteams.common.wire.BatchRegister`), holds one
liveliness token (``alive/<a>-<b>``), one journal (``state/agents-<a>-<b>.jnl``: each step's
batch and the aggregate it acted on, in one write) and one closing Report; a killed group
restarts from its journal exactly, as an agent does. It is one identity: with ``--secure`` its
certificate is ``group-<a>-<b>`` and the router lets it put only on its own keys.

Structures other than the base model step their agents one law at a time inside the group (the
same message, the same numbers as one process each). Consensus and predicted modes run groups
unbatched (agents/group.py).
"""

from __future__ import annotations

import io
import json
import os
import time

import numpy as np

from deepteams.agents.agent import AgentOptions
from deepteams.agents.serve import Done, Stop, serve
from deepteams.common.control.controller import GlobalPolicy, LocalLQ, boxes_for, make_gauge_for
from deepteams.common.control.local_team import LocalTeam
from deepteams.common.errors import InfeasibleError, ProtocolError, SolverError
from deepteams.common.model.noise import agent_noise
from deepteams.common.runtime.bus import (
    Outbox,
    make_config,
    open_session,
    use_lean_runtime,
)
from deepteams.common.runtime.journal import Journal, JournalView, read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import aggregates_of, note_aggregate
from deepteams.common.security import apply_tls
from deepteams.common.structures import TeamStructure, structure_of
from deepteams.common.structures.base import BaseStructure
from deepteams.common.structures.core import Member
from deepteams.common.wire import (
    CLOUD,
    Batch,
    BatchRegister,
    Control,
    Deep,
    Keys,
    Params,
    decode,
    packed,
    rows,
)

__all__ = ["GroupLaw", "Group", "run_batched", "group_resume", "note_group_result", "batched"]


def batched(opts: AgentOptions) -> bool:
    """Whether a group of these options runs batched (one message per step)."""
    return opts.mode == "broadcast"


class GroupLaw:
    """The laws of the members a..b at once: ``act(k, x (K, d_x), X, solution) -> u (K, d_u)``.

    The base model: one global problem for the group (it depends on the public parameters
    only) and every local problem in one :class:`LocalTeam` pass, the simulator's arithmetic
    (common/structures/base.py, ``_run_phase``), so row j equals agent a + j's own law. Other
    structures (or a smaller team after a permanent loss under Example 1's deep-state reference,
    whose global weights depend on each agent's own factor ratio): one law per member.
    """

    def __init__(self, st: TeamStructure, public: np.ndarray, members: list[Member], *, method: str,
                 templates: dict | None, n: int) -> None:
        sc = st.sc
        self.st, self.K, self.d_x = st, len(members), sc.d_x
        self.last_slack = 0.0
        scp = sc.for_phase(members[0].phase)
        self.fast = isinstance(st, BaseStructure) and (n == sc.n or scp.local_reference != "deep_state")
        self.laws = []
        if not self.fast:
            self.laws = [st.law(public, mb, method=method, templates=templates, n=n) for mb in members]
            return
        p = st._public(public, n)
        gauge = make_gauge_for(p, method)
        boxes = boxes_for(scp, gauge, p)
        alpha = np.array([mb.alpha for mb in members])
        gamma = np.array([mb.gamma for mb in members])
        self.kappa = gauge.kappa(alpha, gamma)
        r = np.stack([np.asarray(mb.r, float) for mb in members])
        self.dr = r - self.kappa[:, None] * p.r_bar[None, :]
        self.glob = GlobalPolicy(scp, gauge, boxes)
        self.lq: LocalLQ | None = None
        self.team: LocalTeam | None = None
        self.own = None
        self.priced = False
        if boxes is None:
            self.lq = LocalLQ(scp)
        else:
            self.team = LocalTeam(scp, boxes, self.kappa, price_weights=alpha / gamma)
            if templates:
                self.team.make.templates.update(templates)  # the shared QP matrices, built before fork
            self.priced = boxes.priced
            if boxes.announced and boxes.own_u is not None:
                self.own = boxes.own_u.of(self.kappa)
        self.last_global = np.zeros(sc.d_u)

    def act(self, k: int, x: np.ndarray, X: np.ndarray, solution: np.ndarray | None) -> np.ndarray:
        if not self.fast:
            u = np.stack([law.act(k, x[j], X, solution) for j, law in enumerate(self.laws)])
            self.last_slack = max(law.last_slack for law in self.laws)
            return u
        glob = self.glob
        xbar = X[0]
        vbar = glob.global_action(k, xbar) if solution is None else glob.take(k, solution, self.d_x)
        self.last_global = vbar
        dx = x - self.kappa[:, None] * xbar[None, :]
        if self.lq is not None:
            dv = self.lq.local_action(k, dx, self.dr)
            self.last_slack = glob.last_slack
            return dv + self.kappa[:, None] * vbar[None, :]
        assert self.team is not None
        price = glob.price(k, xbar) if self.priced else None
        dv = self.team.local_action(k, dx, self.dr, glob.plan, price=price)
        self.last_slack = max(glob.last_slack, self.team.last_slack)
        u = dv + self.kappa[:, None] * vbar[None, :]
        if self.own is not None:  # LocalRHC.project, row by row
            u = np.minimum(np.maximum(u, self.own[0]), self.own[1])
        return u


class Group:
    """Agents a..b of one process between messages: registration, deep states, steps."""

    def __init__(self, opts_list: list[AgentOptions], session, journal: Journal | None,
                 resume: JournalView | None) -> None:
        first = opts_list[0]
        sc = first.scenario
        self.opts, self.sc = first, sc
        self.ids = [o.agent for o in opts_list]
        self.a, self.b = self.ids[0], self.ids[-1]
        if self.ids != list(range(self.a, self.b + 1)):
            raise ValueError(f"a batched group's agents are a range, found {self.ids[:5]}...")
        self.K = len(self.ids)
        self.st = first.structure if first.structure is not None else structure_of(sc)
        self.shapes = self.st.shapes
        self.keys = Keys(first.run)
        self.batch_key = self.keys.batch(self.a, self.b)
        self.register_key = self.keys.group_register(self.a, self.b)
        self.report_key = self.keys.group_report(self.a, self.b)
        self.token_key = self.keys.alive(Keys.group_name(self.a, self.b))
        self.phase = 0
        self._set_members(0)
        d_x, d_u, T = sc.d_x, sc.d_u, sc.T
        self.x = np.full((T, self.K, d_x), np.nan)
        self.u = np.zeros((T, self.K, d_u))
        self.xhat = np.full((T, d_x), np.nan)
        self.xk = np.stack([sc.x0[i] for i in self.ids]).astype(float)
        self.x[0] = self.xk
        self.u_prev = np.zeros((self.K, d_u))
        self.W = np.stack([agent_noise(sc.seed, i, T, d_x, sc.noise_std) for i in self.ids], axis=1)
        self.law: GroupLaw | None = None
        self.law_phase = self.law_epoch = -1
        self.team_n = sc.n
        self.take_global = False
        self.pending: Deep | None = None
        self.k = self.steps = 0
        self.status = "starting"
        self.max_slack = 0.0
        self.dropped = self.lagged = self.qp_failures = 0
        self.last_failure = ""
        self.solve_ns = self.msg_ns = self.last_solve_ns = 0
        self.X_prev = np.zeros((self.st.m, d_x))
        self.resumed = False
        self.t_published = time.monotonic()
        self.out = Outbox(session, self.a)
        self.journal = journal
        if journal is not None:
            self.out.persist(journal, resume=resume)
        if first.resume and resume:
            self._resume(resume)
        self._source = {"params": self.keys.params, "deep": self.keys.deep, "stop": self.keys.ctl("stop")}

    def _set_members(self, phase: int) -> None:
        self.members = [self.st.member(i, phase) for i in self.ids]
        self.C = np.stack([np.asarray(mb.c, float) for mb in self.members])  # (K, m)
        sc = self.sc
        self.same_plant = all(mb.A is sc.A and mb.B is sc.B for mb in self.members)

    def _resume(self, view: JournalView) -> None:
        r = group_resume(view, self.keys, self.a, self.b, self.shapes, self.st.m)
        if r is None:
            return
        step, xs, us, Xs, slack = r
        for k, x in xs.items():
            self.x[k] = x
        for k, u in us.items():
            self.u[k] = u
        for k, X in Xs.items():
            self.xhat[k] = self.st.deep_state(X)
        self.k = self.steps = step
        self.max_slack = slack
        self.xk = xs[step].copy()
        self.u_prev = us.get(step - 1, np.zeros((self.K, self.sc.d_u))).copy()
        self.X_prev = Xs.get(step - 1, self.X_prev)
        self.phase = self.sc.phase_index(step)
        self._set_members(self.phase)
        self.resumed = True

    # -- the plant and the aggregate
    def advance(self, k: int, u: np.ndarray) -> None:
        if self.same_plant:  # the simulators' x @ A.T + u @ B.T + w
            self.xk = self.xk @ self.sc.A.T + u @ self.sc.B.T + self.W[k]
            return
        for j, mb in enumerate(self.members):  # Plant.advance, member by member
            self.xk[j] = (self.xk[j][None, :] @ mb.A.T + u[j][None, :] @ mb.B.T)[0] + self.W[k, j]

    def partial(self, x: np.ndarray, C: np.ndarray | None = None) -> np.ndarray:
        """The sum of the members' contributions c_i x_i' (m, d_x), in agent order."""
        return self.st.partial(self.C if C is None else C, x)

    # -- publishing
    def publish(self) -> None:
        t = time.thread_time_ns()
        if self.journal is not None and self.k > 0:  # with the batch, in its write
            note_aggregate(self.journal, self.a, self.k - 1, self.X_prev)
        self.t_published = time.monotonic()
        self._put_batch(self.k, self.xk, self.u_prev, self.C)
        self.msg_ns += time.thread_time_ns() - t

    def _put_batch(self, k: int, x: np.ndarray, u_prev: np.ndarray, C: np.ndarray) -> None:
        key = self.batch_key
        self.out.put(key, Batch(self.a, k, self.out.next_seq(key), time.time_ns(), count=self.K, x=x,
                                u_prev=u_prev, partial=tuple(self.partial(x, C).reshape(-1).tolist()),
                                slack=self.max_slack, solve_ns=self.last_solve_ns))

    # -- what agents/serve.py needs of a member
    @property
    def report_id(self) -> int:
        return self.a

    @property
    def own_keys(self) -> tuple[str, ...]:
        return (self.register_key, self.batch_key, self.report_key)

    def register(self) -> None:
        running = self.phase > 0 or self.status == "running" or self.resumed
        mbs = self.members
        self.out.put(self.register_key, BatchRegister(
            self.a, self.k if running else -1, self.out.next_seq(self.register_key), time.time_ns(),
            count=self.K, alpha=np.array([mb.alpha for mb in mbs]), c=self.C,
            gamma=np.array([mb.gamma for mb in mbs]), r=np.stack([np.asarray(mb.r, float) for mb in mbs]),
            pid=os.getpid(), epoch=self.phase))

    def rejoin(self) -> None:
        """Register again and repeat the batches of the last two steps (a restarted server
        resumes from them)."""
        self.register()
        self.repeat_batches((self.k - 1, self.k))

    def repeat_batches(self, steps) -> None:
        """Publish again the batches of these steps (the same rows, new sequence numbers)."""
        for j in steps:
            if j < 0:
                continue
            C = np.stack([np.asarray(self.st.member(i, self.sc.phase_index(j)).c, float) for i in self.ids])
            u_prev = self.u[j - 1] if j > 0 else np.zeros((self.K, self.sc.d_u))
            self._put_batch(j, self.x[j], u_prev, C)

    # -- messages
    def on_params(self, p: Params) -> None:
        if self.sc.phase_index(max(p.step, 0)) != self.phase or p.epoch <= self.law_epoch:
            return
        public = np.array(p.public)
        self.st.check_public(public)
        first = self.law is None
        shared = self.opts.templates if self.phase == 0 and p.n == self.sc.n else None
        self.law = GroupLaw(self.st, public, self.members, method=self.opts.method, templates=shared, n=p.n)
        self.law_phase, self.law_epoch, self.team_n = self.phase, p.epoch, p.n
        self.take_global = p.solver == self.opts.method
        if first and (self.phase == 0 or self.resumed):
            self.resumed = False
            self.status = "running"
            self.publish()
        if self.pending is not None and self.pending.step == self.k:
            d, self.pending = self.pending, None
            self.on_deep(d)

    def on_deep(self, d: Deep) -> None:
        if d.step > self.k and self.law is not None \
                and time.monotonic() - self.t_published > self.opts.rejoin_after:
            self.catch_up(d.step)
        if d.step != self.k:
            return
        if self.law is None or self.law_phase < self.phase:
            self.pending = d
            return
        solution = np.array(d.glob) if d.glob and self.take_global else None
        self.step(rows(d.X, self.st.m, self.sc.d_x, "X"), solution)

    def catch_up(self, step: int) -> None:
        """Rejoin at ``step`` after a hang: no actuation (u = 0) through the steps missed."""
        self.lagged += step - self.k
        # Its last batch may have died with its session (a partition longer than the lease):
        # sent again, or the server's record of that step would lack its rows.
        self.repeat_batches((self.k,))
        while self.k < step:
            self.u[self.k] = 0.0
            self.u_prev = np.zeros((self.K, self.sc.d_u))
            self.advance(self.k, self.u_prev)
            self.k += 1
            self.x[self.k] = self.xk
        if self.sc.phase_index(step) != self.phase:
            self.phase = self.sc.phase_index(step)
            self._set_members(self.phase)
            self.register()

    def step(self, X: np.ndarray, solution: np.ndarray | None = None) -> None:
        sc, k = self.sc, self.k
        assert self.law is not None
        self.xhat[k] = self.st.deep_state(X)
        self.X_prev = X
        t = time.thread_time_ns()
        try:
            try:
                u = self.law.act(k, self.xk, X, solution)
            except ProtocolError:  # a solution that does not fit this step: solve it here
                self.dropped += 1
                u = self.law.act(k, self.xk, X, None)
            if not np.isfinite(u).all():
                raise SolverError(f"agents {self.a}-{self.b}: a non-finite action at step {k}")
        except (SolverError, InfeasibleError) as exc:
            u = np.zeros((self.K, sc.d_u))  # no actuation this step, inside every box
            self.qp_failures += 1
            self.last_failure = f"step {k}: {exc}"
        self.last_solve_ns = time.thread_time_ns() - t
        self.solve_ns += self.last_solve_ns
        self.max_slack = max(self.max_slack, self.law.last_slack)
        self.u[k] = u
        self.steps = k + 1
        if k == sc.T - 1:
            self.status = "finished"
            raise Done
        self.advance(k, u)
        self.u_prev = u
        self.k = k = k + 1
        self.x[k] = self.xk
        if k in sc.phase_starts:
            self.phase = sc.phase_index(k)
            self._set_members(self.phase)
            self.register()
        self.publish()

    def handle(self, tag: str, payload: bytes, key: str | None = None) -> None:
        if key is not None and key != self._source[tag]:
            raise ProtocolError(f"a {tag} message on {key!r}, expected {self._source[tag]!r}")
        t = time.thread_time_ns()
        if tag == "params":
            p = decode(payload, self.shapes, expect=Params, sender=CLOUD)
            if not 1 <= p.n <= self.sc.n:
                raise ProtocolError(f"params for n = {p.n}, this run has n = {self.sc.n}")
            self.msg_ns += time.thread_time_ns() - t
            self.on_params(p)
        elif tag == "stop":
            c = decode(payload, self.shapes, expect=Control, sender=CLOUD)
            if self.status != "finished":
                self.status = "stopped: " + c.reason
            raise Done
        else:
            d = decode(payload, self.shapes, expect=Deep, sender=CLOUD)
            if not 0 <= d.step < self.sc.T:  # the server broadcasts steps 0 .. T - 1 only
                raise ProtocolError(f"a deep state for step {d.step}, this run has steps 0..{self.sc.T - 1}")
            self.msg_ns += time.thread_time_ns() - t
            self.on_deep(d)

    def meta(self, counters: dict, cpu_ns: int) -> dict:
        return {"agents": [self.a, self.b], "steps": self.steps, "status": self.status,
                "max_slack": self.max_slack, "finished_at": time.time(), "dropped": self.dropped,
                "lagged": self.lagged, "qp_failures": self.qp_failures, "last_failure": self.last_failure,
                "epoch": self.law_epoch, "team_n": self.team_n, "solve_ns": self.solve_ns,
                "msg_ns": self.msg_ns, "cpu_ns": cpu_ns, **counters}


def group_resume(view: JournalView, keys: Keys, a: int, b: int, shapes, m: int):
    """(step, xs, us, Xs, slack) of group a..b from its journal, None before its first batch:
    every journaled batch's rows and every aggregate it acted on (facts ``X/<a>``)."""
    K, d_x, d_u = b - a + 1, shapes.d_x, shapes.d_u
    xs: dict[int, np.ndarray] = {}
    us: dict[int, np.ndarray] = {}
    last = None
    for r in view.sent(keys.batch(a, b)):
        try:
            bt = decode(r.body, shapes, expect=Batch, sender=a)
            x, up = packed(bt.x, K, d_x, "x"), packed(bt.u_prev, K, d_u, "u_prev")
        except ProtocolError:
            continue
        xs[bt.step] = x.copy()
        if bt.step > 0:
            us[bt.step - 1] = up.copy()
        last = bt
    if last is None:
        return None
    return last.step, xs, us, aggregates_of(view, a, m, d_x), float(last.slack)


def note_group_result(journal: Journal, a: int, b: int, x: np.ndarray, u: np.ndarray, xhat: np.ndarray,
                      meta: dict) -> None:
    """Group a..b's result, one fact ``results/<a>-<b>``: x (T, K, d_x), u (T, K, d_u), the deep
    state it acted on (T, d_x) and its counters (common/runtime/views.py reads it per agent)."""
    buf = io.BytesIO()
    np.savez(buf, x=x, u=u, xhat=xhat, meta=np.array(json.dumps(meta)))
    journal.fact(f"results/{Keys.group_name(a, b)}", buf.getvalue())
    journal.flush()


def run_batched(opts_list: list[AgentOptions]) -> int:
    """Run group a..b on one Zenoh session until the run ends (agents/serve.py). Exit codes as
    an agent's: 0 done, 3 interrupted, 1 failed (timed out)."""
    first = opts_list[0]
    stop = Stop()
    journal, journaled = None, None
    if first.out is not None:
        path = RunDir(first.out).group([o.agent for o in opts_list])
        journal = Journal(path, first.run, fresh=not first.resume)
        journaled = read_journal(path, first.run) if first.resume else None
    cpu0 = time.process_time_ns()
    use_lean_runtime()
    conf = make_config("client", connect=first.connect)
    if first.certs is not None:
        from deepteams.common.security.certs import group_role

        apply_tls(conf, first.certs, group_role(opts_list[0].agent, opts_list[-1].agent))
    with open_session(conf, f"agents {opts_list[0].agent}-{opts_list[-1].agent}") as session:
        g = Group(opts_list, session, journal, journaled)
        if g.resumed and g.k == g.sc.T - 1:  # killed after its last batch: only the end is left
            g.status, g.steps = "finished", g.sc.T
        code, (counters,) = serve(session, first, [g], stop, journal)
    if journal is not None:
        meta = g.meta(counters, time.process_time_ns() - cpu0)
        note_group_result(journal, g.a, g.b, g.x, g.u, g.xhat, meta)
    g.out.close()
    return code
