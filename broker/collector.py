"""``deepteams broker --mode consensus``: the router of a consensus run across hosts, and its outputs.

A consensus run has no cloud server in the loop: the peers estimate the aggregate by K rounds
with their neighbours (consensus/node.py). Across hosts (``deepteams agent --mode consensus``)
every peer is a client of this router, which forwards each peer's rounds to its neighbours only
(they alone subscribe to them; with ``--certs`` its access control admits nothing else:
deepteams.common.security.acl.consensus_router_access_control). The router takes no part in the
rounds: the numbers are those of ``deepteams run --mode consensus`` on one machine, bit for bit.

The outputs come from the peers over Zenoh, not from files: when peer i's closing Report
arrives, the broker asks for its result (a query on ``agent/<i>/result``, answered by the peer
before it closes: its trajectory, the estimates it acted on and its counters, the record its
own journal keeps), asking again every :data:`RETRY_S` until it has it. Each result is checked
(size, shapes, the agent it names, the consensus options it ran: ``fingerprint``) and kept as
that agent's result in ``--out``/state, and the summary and trajectory are then those of
``deepteams run`` (agents/summary.py: the same function builds both), plus what only the broker
knows (``consensus``, ``collected``). A peer that ran other options than the broker's (another
graph, K or acceleration: a host given other flags) fails the run, named.

The peers take no step before the broker's subscriptions have reached them (they wait until
its token ``collector/alive``, declared after them; consensus.node.Node.wait_for_broker): the broker
sees every peer's token, States and end, however early a host started.

The broker ends when it has all n results (exit 0), when SIGINT/SIGTERM stop it (3), or with
exit 1 when a peer has not appeared within ``--register-timeout``, when one left (its
liveliness token gone: lost for good on its host, or cut off longer than Zenoh's lease) without
its result and did not come back within that time, or when no peer has sent anything for that
long; its summary then names them. Whenever it ends without all results it sends ``ctl/stop``
with the reason: every peer still running ends as ``stopped: <reason>`` (exit 0, its host then
exits 1 saying so) instead of waiting ``--round-timeout`` for every round of a lost neighbour.
"""

from __future__ import annotations

import io
import json
import queue
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from deepteams.common.errors import ProtocolError, RunError
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.bus import Inbox, Outbox, make_config, open_session
from deepteams.common.runtime.files import replace_text
from deepteams.common.runtime.journal import Journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import note_result
from deepteams.common.security import (
    consensus_router_access_control,
    plain_endpoint,
    secure_config,
    tls_endpoint,
)
from deepteams.common.security.certs import SERVER
from deepteams.common.structures import TeamStructure, structure_of
from deepteams.common.wire import CLOUD, Control, Keys, Report, decode
from deepteams.consensus.node import RESULT_LIMIT, result_key
from deepteams.consensus.protocol import ConsensusConfig, Topology, fingerprint

__all__ = ["CollectorOptions", "collect", "collector_config", "check_result", "RETRY_S"]

RETRY_S = 0.5
"""Seconds between two queries for a result not received yet (the peer's queryable may not have
reached the router when its Report did)."""

QUERY_S = 5.0
"""How long one query waits for its reply."""


@dataclass
class CollectorOptions:
    scenario: Scenario
    run: str
    consensus: ConsensusConfig
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)  # a client of an external router instead
    out: Path | None = None
    certs: Path | None = None
    method: str = "decomposed"
    register_timeout: float = 120.0  # every peer seen, and then some traffic, at least this often


def collector_config(o: CollectorOptions, topo: Topology) -> zenoh.Config:
    """A router on ``listen`` (or a client of ``connect``); with ``certs`` mutual TLS as
    ``server`` and, as the router, the consensus access control of the run's graph."""
    option = "--connect" if o.connect else "--listen"
    endpoints = o.connect or o.listen
    for ep in endpoints:
        if o.certs is None:
            plain_endpoint(ep, option)
        else:
            tls_endpoint(ep, option, strict=True)
    conf = make_config("client" if o.connect else "router", listen=[] if o.connect else o.listen,
                       connect=o.connect)
    if o.certs is not None:
        n = topo.adj.shape[0]
        acl = None if o.connect else consensus_router_access_control(
            o.run, {i: topo.neighbors(i) for i in range(n)})
        secure_config(conf, o.certs, SERVER, acl)
    return conf


def check_result(body: bytes, i: int, st: TeamStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Peer i's result (x, u, xhat, meta) from the bytes of its answer; ProtocolError unless it
    is an npz of this scenario's shapes naming agent i."""
    sc = st.sc
    if len(body) > RESULT_LIMIT:
        raise ProtocolError(f"agent {i}'s result: {len(body)} bytes, more than the cap of {RESULT_LIMIT}")
    try:
        with np.load(io.BytesIO(body), allow_pickle=False) as z:
            x, u, xhat, meta = z["x"], z["u"], z["xhat"], json.loads(str(z["meta"]))
    except Exception as exc:  # noqa: BLE001 - hostile bytes raise many types
        raise ProtocolError(f"agent {i}'s result is not a result npz: {type(exc).__name__}: {exc}") from None
    shapes = {"x": (sc.T, sc.d_x), "u": (sc.T, sc.d_u), "xhat": (sc.T, sc.d_x)}
    for name, a in (("x", x), ("u", u), ("xhat", xhat)):
        if a.dtype != np.float64 or a.shape != shapes[name]:
            raise ProtocolError(f"agent {i}'s result: {name} is {a.dtype} {a.shape}, "
                                f"expected float64 {shapes[name]}")
    if not isinstance(meta, dict) or meta.get("agent") != i:
        who = meta.get("agent") if isinstance(meta, dict) else meta
        raise ProtocolError(f"agent {i}'s result names agent {who!r}")
    return x, u, xhat, meta


class _Stop(Exception):
    pass


class Collector:
    """The results of the run's n peers, received over the session into ``out``/state."""

    def __init__(self, o: CollectorOptions, st: TeamStructure, session: zenoh.Session, out: Path,
                 topo: Topology) -> None:
        self.o, self.st, self.session, self.out = o, st, session, out
        self.fingerprint = fingerprint(topo, o.consensus.accel)
        self.mismatched: list[int] = []  # peers whose result says they ran other consensus options
        self.n = st.sc.n
        self.keys = Keys(o.run)
        self.inbox = Inbox()
        self.replies: queue.SimpleQueue = queue.SimpleQueue()
        # A peer takes no step before the token declared after these subscriptions has reached
        # it (consensus.node.Node.wait_for_broker), so they are in place. The router accepts
        # peers before zenoh.open returns (~0.5 s after it listens, more under load): peers
        # used to run meanwhile, and one lost before these subscriptions left nothing to
        # deliver (its token gone, its States past): "never appeared". (A subscriber that
        # matches the peers' keys is not enough: a recorder of the run's ``**`` is one.)
        self.subs = [self.inbox.liveliness(session, self.keys.all_alive),
                     self.inbox.subscribe(session, self.keys.all_states, "state"),
                     self.inbox.subscribe(session, self.keys.all_reports, "report")]
        self.ready = session.liveliness().declare_token(self.keys.collector_alive)
        self.outbox = Outbox(session, CLOUD, cache=0)
        self.seen: set[int] = set()
        self.gone: dict[int, float] = {}  # a peer whose token went, without its result: since when
        self.reported: set[int] = set()
        self.results: set[int] = set()
        self.asked: dict[int, float] = {}
        self.rejected: list[str] = []
        self.stopping = False

    def _ask(self, i: int) -> None:
        replies = self.replies

        def on_reply(reply: zenoh.Reply) -> None:  # only hands the bytes over
            ok = reply.ok
            if ok is not None:
                replies.put((i, ok.payload.to_bytes()))

        self.asked[i] = time.monotonic()
        self.session.get(result_key(self.keys, i), on_reply, timeout=QUERY_S)

    def _keep(self, i: int, body: bytes) -> None:
        if i in self.results:
            return
        try:
            x, u, xhat, meta = check_result(body, i, self.st)
        except ProtocolError as exc:
            self.rejected.append(str(exc))
            return
        if meta.get("consensus") != self.fingerprint:
            self.mismatched.append(i)
        journal = Journal(RunDir(self.out).agent(i), self.o.run, fresh=True)
        try:
            note_result(journal, i, x, u, xhat, meta)
        finally:
            journal.close()
        self.results.add(i)

    def _handle(self, item) -> None:
        tag, key, payload = item
        if tag == "wake":
            return
        try:
            i = self.keys.sender_of(key)
        except ProtocolError:
            return
        if not 0 <= i < self.n:
            return
        if tag == "alive":
            self.seen.add(i)
            self.gone.pop(i, None)
        elif tag == "gone":
            self.seen.add(i)  # it was there (its token's appearance may have been missed)
            if i not in self.results:
                self.gone.setdefault(i, time.monotonic())
        elif tag == "state":
            # A peer's State says it is there too: a token declared while this subscriber's
            # history was being taken can be missed (seen once in CI under load: a peer that had
            # stepped 100 steps was reported as never having appeared).
            self.seen.add(i)
        elif tag == "report":
            try:
                decode(payload, self.st.shapes, expect=Report, sender=i)
            except ProtocolError as exc:
                self.rejected.append(f"agent {i}'s report: {exc}")
                return
            self.reported.add(i)

    def run(self) -> None:
        """Until every result is in; RunError when the peers do not appear or fall silent."""
        t_start = last_heard = time.monotonic()
        limit = self.o.register_timeout
        while len(self.results) < self.n:
            item = self.inbox.get(0.05)
            while item is not None:
                last_heard = time.monotonic()
                self._handle(item)
                item = self.inbox.get(0)
            while True:
                try:
                    self._keep(*self.replies.get_nowait())
                except queue.Empty:
                    break
            if self.stopping:
                raise _Stop
            now = time.monotonic()
            for i in sorted(self.reported - self.results):
                if now - self.asked.get(i, -RETRY_S) >= RETRY_S:
                    self._ask(i)
            missing = sorted(set(range(self.n)) - self.results)
            if len(self.seen) < self.n and now - t_start > limit:
                absent = sorted(set(range(self.n)) - self.seen)
                raise RunError(f"{_agents(absent)} never appeared within {limit:g} s "
                               "(--register-timeout)")
            away = sorted(i for i, t in self.gone.items() if i not in self.results and now - t > limit)
            if away:  # lost for good on its host (or cut off): the run cannot be exact any more
                raise RunError(f"{_agents(away)} left the run without a result and did not come "
                               f"back within {limit:g} s (--register-timeout)")
            if now - last_heard > limit:
                raise RunError(f"no peer has sent anything for {limit:g} s; results missing for "
                               f"{_agents(missing)}")

    def stop(self, reason: str) -> None:
        """Tell every peer the run is over (ctl/stop): they end as stopped, not crashed."""
        key = self.keys.ctl("stop")
        self.outbox.put(key, Control(CLOUD, -1, self.outbox.next_seq(key), time.time_ns(), reason=reason))
        time.sleep(0.2)  # the stop leaves before the router closes

    def close(self) -> None:
        self.ready.undeclare()
        for s in self.subs:
            s.undeclare()
        self.outbox.close()


def _agents(ids: list[int]) -> str:
    """``agent 2``, ``agents 0, 1, 3`` (the first 20, and how many more)."""
    listed = ", ".join(map(str, ids[:20])) + (f" (and {len(ids) - 20} more)" if len(ids) > 20 else "")
    return f"agent{'s' if len(ids) != 1 else ''} {listed}"


def collect(o: CollectorOptions) -> int:
    """Be the router of a consensus run across hosts and write its outputs; the exit code."""
    from deepteams.agents.processes import RunOptions
    from deepteams.agents.summary import summarize
    from deepteams.agents.topology import run_topology

    sc = o.scenario
    st = structure_of(sc)
    st.check_runtime("consensus", o.method)
    topo = run_topology(o.consensus, sc)
    conf = collector_config(o, topo)
    tmp = tempfile.TemporaryDirectory(prefix="deepteams-broker-") if o.out is None else None
    out = Path(o.out) if o.out is not None else Path(tmp.name)
    run_dir = RunDir(out)
    run_dir.claim()
    try:
        run_dir.clear_state()  # an earlier run's results
        t0 = time.time()
        status, failure, code = "finished", None, 0
        with open_session(conf, "consensus broker") as session:
            c = Collector(o, st, session, out, topo)

            def on_signal(signum, _frame) -> None:
                c.stopping = True
                c.inbox.wake()

            old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                c.run()
                if c.mismatched:
                    raise RunError(f"{_agents(sorted(c.mismatched))} ran other consensus options (graph, "
                                   "weights, rounds or acceleration) than this broker's: give every host "
                                   "and the broker the same")
            except _Stop:
                status, code = "interrupted", 3
                c.stop("interrupted")
            except RunError as exc:
                status, failure, code = "failed", str(exc), 1
                c.stop(f"failed: {exc}")
            finally:
                for sig, handler in old.items():
                    signal.signal(sig, handler)
                c.close()
        endpoint = (o.connect or o.listen or ["?"])[0]
        summary = summarize(st, out, o.run, RunOptions(scenario=sc, mode="consensus", method=o.method),
                            status, failure, t0, t0, endpoint)
        summary.update({
            "secure": o.certs is not None,
            "source": "deepteams broker --mode consensus (the peers' results, received over Zenoh)",
            "consensus": {"topology": o.consensus.topology, "weights": o.consensus.weights,
                          "accel": o.consensus.accel, "rounds": topo.rounds, "rho": topo.rho,
                          "edges": len(topo.edges()), "links": "through this router"},
            "collected": {"results": len(c.results), "reports": len(c.reported),
                          "rejected": c.rejected[:20], "other_options": sorted(c.mismatched)},
            "recording": None,
            "wall_s": time.time() - t0,
        })
        if o.out is not None:
            replace_text(run_dir.summary, json.dumps(summary, indent=1))
        cost = summary["cost"]
        print(f"{sc.name} (consensus across hosts, {summary['status']}): n={sc.n} T={sc.T} "
              + (f"cost {cost:.10g}" if cost is not None else "cost unavailable (incomplete)")
              + (f" -> {out}" if o.out is not None else ""))
        if failure:
            print(f"deepteams broker: {failure}", file=sys.stderr)
        return code
    finally:
        run_dir.release()
        if tmp is not None:
            tmp.cleanup()
