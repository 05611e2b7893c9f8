"""The loop of an agent process, whatever it steps: one agent, a group of agents, a batched group.

Each thing the process steps is a :class:`Member` (an :class:`~deepteams.agents.agent.Agent`
or a batched :class:`~deepteams.agents.batch.Group`): it registers, answers the server's
messages and, after silence, registers again. :func:`serve` subscribes the server's parameters,
deep states and stop once for all of them, holds their liveliness tokens, registers them, hands
every message to each in order until none is left, then sends their closing Reports and lets
them leave.
"""

from __future__ import annotations

import signal
import time
from typing import Any, Protocol

import zenoh

from deepteams.common.errors import ProtocolError
from deepteams.common.runtime.bus import Inbox, Outbox, send_report
from deepteams.common.runtime.journal import Journal
from deepteams.common.runtime.journal_service import linger, serve_journal
from deepteams.common.wire import Keys, is_stop

__all__ = ["Done", "Member", "Stop", "serve", "connected",
           "REPORT_LINGER_S", "SILENT_STEPS", "STOP_DRAIN_S"]

REPORT_LINGER_S = 0.3  # after the closing Reports: time for them to leave before the session closes
SILENT_STEPS = 3.0  # silence of this many typical steps (and rejoin_after) before rejoining
STOP_DRAIN_S = 2.0  # on the stop: at most this long for the deep states it overtook (ends when done)


class Done(Exception):
    """The run is over for this member (finished, stopped or interrupted)."""


class Member(Protocol):
    """What :func:`serve` steps: one agent or one batched group."""

    out: Outbox
    status: str
    phase: int  # the phase of the scenario it is in
    law_phase: int  # the phase of the law it holds (behind: it waits for the server's parameters)
    k: int  # its step
    dropped: int  # messages it refused

    @property
    def report_id(self) -> int: ...  # the sender id of its Report
    @property
    def report_key(self) -> str: ...
    @property
    def token_key(self) -> str: ...
    @property
    def own_keys(self) -> tuple[str, ...]: ...  # every key it puts on, declared before it registers

    def register(self) -> None: ...
    def rejoin(self) -> None: ...
    def handle(self, tag: str, payload: bytes, key: str | None = None) -> None: ...  # Done at the end


class Stop:
    """SIGINT and SIGTERM: set :attr:`flag` and wake the inbox (the loop then ends, interrupted)."""

    def __init__(self) -> None:
        self.flag = False
        self.inbox = Inbox()
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)

    def _on_signal(self, _signum: int, _frame: Any) -> None:
        self.flag = True
        self.inbox.wake()


def connected(session: zenoh.Session) -> bool:
    """Whether this client has a router now (False between a lost session and Zenoh's
    reconnection, e.g. while its host is cut off for longer than the lease)."""
    try:
        return bool(session.info.routers_zid())
    except zenoh.ZError:  # a session closing: nothing to rejoin through
        return False


def serve(session: zenoh.Session, opts: Any, members: list[Member], stop: Stop,
          journal: Journal | None) -> tuple[int, list[dict]]:
    """Run ``members`` (``opts``: the first one's AgentOptions) on ``session`` until each is done.

    Returns the exit code (0 done, 3 interrupted, 1 timed out) and each member's Outbox
    counters. A member whose status is already "finished" (a group restarted after its last
    batch) only reports.
    """
    keys = Keys(opts.run)
    inbox = stop.inbox
    subs = [inbox.subscribe(session, keys.params, "params"),
            inbox.subscribe(session, keys.deep, "deep"),
            inbox.subscribe(session, keys.ctl("stop"), "stop")]
    for m in members:
        # Every publisher, declared before it registers: a declaration makes the router
        # recompute its routes (O(its key expressions) each), so agents declaring their state
        # publishers at step 0 and their Report publishers at the stop made those two moments
        # slow. (A group of agents declares none: common/runtime/cache.py.)
        for key in m.own_keys:
            m.out.publisher(key)
    tokens = [session.liveliness().declare_token(m.token_key) for m in members]
    service = serve_journal(session, keys, None, journal) \
        if opts.serve_journal and journal is not None else None
    live = [m for m in members if m.status != "finished"]  # not yet done, in order
    for m in live:
        m.register()
    try:
        code = _loop(session, opts, live, stop)
    finally:
        for m in members:
            send_report(m.out, m.report_key, m.report_id, m.k)
        # Let the Reports leave before the session closes: a query to the router is not a
        # flush (a client may answer it locally), so give the transmission queue time to drain.
        time.sleep(REPORT_LINGER_S)
        if service is not None:  # a recorder on another host may still ask for what it missed
            linger(session, keys)
            service.undeclare()
        for t in tokens:
            t.undeclare()
        for sub in subs:
            sub.undeclare()
        counters = [m.out.counters() for m in members]
    return code, counters


def _loop(session: zenoh.Session, opts: Any, live: list[Member], stop: Stop) -> int:
    inbox = stop.inbox
    retry = opts.register_retry  # doubles up to 8 s: a slow launch is not a registration storm
    step_gap, last_deep = 0.0, None  # (s) a running average of the time between deep states
    next_retry = time.monotonic() + retry
    last_heard = time.monotonic()

    def deliver(tag: str, payload: bytes, key: str | None) -> bool:
        """Hand a message to every member; whether any took it (refused by all: not heard)."""
        taken = False
        for m in list(live):
            try:
                m.handle(tag, payload, key)
                taken = True
            except ProtocolError:
                m.dropped += 1
            except Done:
                live.remove(m)
                taken = True
        return taken

    while live:
        if stop.flag:
            for m in live:
                m.status = "interrupted"
            return 3
        item = inbox.get(timeout=0.25)
        now = time.monotonic()
        if item is not None and item[0] != "wake":
            tag, key, payload = item
            if tag == "stop" and is_stop(payload):
                # The stop may overtake the last deep state: hand what follows it first (a stop
                # that is not the server's starts no drain: one that is may follow it).
                deadline = time.monotonic() + STOP_DRAIN_S
                while any(m.status != "finished" for m in live) and time.monotonic() < deadline:
                    more = inbox.get(timeout=0.02)
                    if more is not None and more[0] in ("deep", "params"):
                        deliver(more[0], more[2], more[1])
            if deliver(tag, payload, key):
                last_heard = now
                if tag == "deep":  # the time between deep states: how long a step takes now
                    if last_deep is not None:
                        step_gap = 0.7 * step_gap + 0.3 * (now - last_deep)
                    last_deep = now
                continue
            # Refused by every member (junk on the server's keys): the silence goes on.
        if any(m.law_phase < m.phase for m in live) and now >= next_retry:
            for m in live:
                if m.law_phase < m.phase:
                    m.register()
            retry = min(2.0 * retry, 8.0)
            next_retry = now + retry
        elif now - last_heard > max(opts.rejoin_after, SILENT_STEPS * step_gap) \
                and now >= next_retry and connected(session):
            # Silence mid-run: the cloud server may have been restarted, or this host cut
            # off. Register again with the current step and repeat the last two states, from
            # which a new server resumes (the old one repeats its last broadcast, and a
            # cut-off member catches up). Silence is counted in steps too: a 1000-agent step
            # takes seconds on 2 cores, and 1000 rejoins at once would swamp a server that is
            # only slow. Only while Zenoh has a router: with none (a partition longer than
            # the lease closed the session; Zenoh reconnects by itself) the puts would go
            # nowhere and fill the publisher caches a recorder asks afterwards; the first
            # tick after the reconnection rejoins.
            for m in live:
                if m.status == "running":
                    m.rejoin()
            next_retry = now + opts.rejoin_after
        if now - last_heard > opts.idle_timeout:
            for m in live:
                m.status = "timed out"
            return 1
    return 0

