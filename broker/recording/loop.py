"""The recorder as a process: Zenoh subscriptions, the ready byte, the loop and the drain.

:func:`record` opens the recording (:func:`.opening.open_recording`), feeds the
:class:`.recorder.Recorder` what Zenoh delivers and finishes the file.

Ready / finish protocol (how a supervisor drives it)
    1. Fork (no Zenoh session before the fork), call :func:`record` in the child.
    2. The child writes ``b"R"`` to ``ready_fd`` (and closes it) once its subscriptions are
       declared and the router answered a query sent after them (so it has processed them):
       from then on no sample is missed. Start the agents only after that byte.
    3. At the end of the run, first let the run's processes exit (each publishes its Report),
       then send SIGINT or SIGTERM to the recorder, and close the router it is a client of
       only after it has exited (what the router still queues for it when it closes is lost;
       the report's ``router_connected`` says whether it was still connected at the end). It
       keeps receiving until every sender whose Report it has seen is complete (written >=
       the Report's ``per_key``) and nothing arrived for ``quiet_s``, or ``finish_timeout``
       passed since the signal; a second signal cuts the wait short. It then finishes the
       MCAP file (summary, footer, fsync), writes its report (``report_path``, or in a
       supervised run the fact ``report/<segment>`` of its journal) and exits 0. Wait for it
       for ``finish_timeout`` plus a few seconds.
    SIGKILL leaves every complete chunk readable: chunks close every 0.2 s under load and after
    50 ms without traffic, so a crash loses at most the last 0.2 s received; ``deepteams log
    recover`` rewrites such a file.

Restarts lose nothing
    The subscription is a plain subscriber for the live samples and, once it is declared, one
    history query (:func:`history_selector`) of every publisher's cache
    (``deepteams.common.runtime.bus.Outbox``: Zenoh advanced publishers keeping the last
    :data:`~deepteams.common.runtime.bus.PUBLISHER_CACHE` samples per key); live samples arriving while
    it is out are held until its replies are in (:class:`_History`, which says why this is not
    Zenoh's advanced subscriber). So a recorder started after its predecessor was killed
    receives what was published while none was running. Before handling any sample it
    takes in the earlier segments (:meth:`.recorder.Recorder.seed`: the recovered file of the
    killed one), so the copies it gets again are dropped as duplicates (:mod:`.dedup`) and its
    report counts the whole run. An agent killed while no recorder listened took its cache with
    it; its restart serves what it had journaled (deepteams.common.runtime.restored), and the
    recorder asks for it with one more query of that agent's keys (a group's: its
    ``group/<a>-<b>/`` keys) when its token appears (one already heard from, at most once a
    second). A recording still incomplete at its
    end takes what it lacks from the processes' journals (:func:`from_journals`): what a
    killed recorder had received but not written, what no one was left to serve.

Faults on the log channel
    With a fault log (the supervisor's journal, ``RUN_DIR/state/supervisor.jnl``) the
    loop checks its modification time every :data:`FAULTS_POLL_S` and writes every new or
    changed entry as a ``foxglove.Log`` line (:meth:`.recorder.Recorder.on_faults`).
    If Zenoh cannot be opened (router down and ``wait_s`` = 0) it exits 1 without writing
    ``b"R"`` and removes the empty file.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from deepteams.broker.recording.live import LiveView
from deepteams.broker.recording.opening import (
    JOURNAL_ENV,
    RecorderOptions,
    check_options,
    faults_path,
    open_recording,
)
from deepteams.broker.recording.recorder import Recorder
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.runtime.bus import PUBLISHER_CACHE, make_config
from deepteams.common.runtime.cache import CACHED
from deepteams.common.runtime.files import replace_text
from deepteams.common.runtime.journal import Journal, read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import note_report
from deepteams.common.security import Security, plain_endpoint, tls_endpoint
from deepteams.common.wire import Keys, is_stop

__all__ = ["record", "UNREPORTED_WAIT_S", "FAULTS_POLL_S", "HISTORY_SAMPLES", "history_selector"]

HISTORY_SAMPLES = PUBLISHER_CACHE
"""Samples per key the recorder asks each publisher's cache for when it subscribes."""

def history_samples(opts: RecorderOptions) -> int:
    """:data:`HISTORY_SAMPLES`, times the rounds per step of a consensus run (its peers' round
    keys carry that many messages a step, and cache as many: consensus/node.py)."""
    rounds = opts.params.get("rounds") if isinstance(opts.params, dict) else None
    return HISTORY_SAMPLES * max(1, int(rounds or 1))


def history_selector(root: str, samples: int = HISTORY_SAMPLES) -> str:
    """The recorder's history query: the last ``samples`` of each key of the run from every
    publisher's cache (zenoh 1.10's advanced publishers answer on ``<key>/@adv/...``), the
    replies on the publication keys (``_anyke``). For access-control rules and tests too."""
    return f"{Keys.of_root(root).history}?_max={samples};_anyke"


HISTORY_TIMEOUT_S = 10.0
"""How long the history query waits for the caches' replies (a hung publisher never answers);
live samples are held back until it is done."""


def _item(sample: zenoh.Sample, cached: bool = False) -> tuple:
    """An inbox item of a received sample; ``cached``: its publisher may send it again (a reply
    to the history query; a live sample with source info, from an advanced publisher, or with
    the attachment :data:`~deepteams.common.runtime.cache.CACHED`, from a group's process cache)."""
    if not cached:
        att = sample.attachment
        cached = sample.source_info is not None or (att is not None and att.to_bytes() == CACHED)
    return ("sample", time.time_ns(), str(sample.key_expr), sample.payload.to_bytes(), cached)


class _History:
    """The recorder's subscription as two parts: a plain subscriber for the live samples and one
    query of every publisher's cache, the history first.

    Why not Zenoh's advanced subscriber (zenoh-ext 1.10), which does both: it delivers a sample
    without a sequence number (a plain publisher's: the run's without caches, replay, attacks)
    only if its timestamp is later than the last one delivered from the same timestamp source,
    and every sample through a router carries the router's timestamp. Samples of different
    publishers forwarded by different router threads arrive out of timestamp order, and those
    were dropped: 13 to 21 of 1353 messages of a 40-agent run with caches off. A recorder must keep
    every sample, so the history query is its own and the live samples are what Zenoh delivers.

    ``deliver(item)`` queues an item; live samples that arrive while the query is out are held
    and delivered after its replies (the order the advanced subscriber gave: history, then live).
    """

    def __init__(self, deliver: Callable[[tuple], None]) -> None:
        self._deliver = deliver
        self._lock = threading.Lock()
        self._held: list[tuple] | None = []

    def live(self, item: tuple) -> None:
        with self._lock:
            if self._held is not None:
                self._held.append(item)
                return
        self._deliver(item)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None and reply.ok.kind == zenoh.SampleKind.PUT:
            self._deliver(_item(reply.ok, cached=True))

    def _get(self, session: zenoh.Session, selector: str, handler: Any) -> None:
        session.get(selector, handler, target=zenoh.QueryTarget.ALL,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=HISTORY_TIMEOUT_S)

    def query(self, session: zenoh.Session, selector: str) -> None:
        """Send the history query; live samples are held until its last reply or its timeout."""
        try:
            self._get(session, selector, zenoh.handlers.Callback(self._on_reply, self.release))
        except zenoh.ZError:  # e.g. denied by access control: no history, the live samples still
            self.release()

    def requery(self, session: zenoh.Session, selector: str) -> None:
        """Another query of caches, live samples not held: a restarted process's (its restored
        cache, deepteams.common.sentlog) when its token appears."""
        with contextlib.suppress(zenoh.ZError):  # denied, or the session closing: nothing to add
            self._get(session, selector, self._on_reply)

    def release(self) -> None:
        """Deliver what is held and stop holding (idempotent)."""
        with self._lock:
            held, self._held = self._held, None
            for item in held or ():
                self._deliver(item)  # under the lock: a live sample arriving now waits its turn


FAULTS_POLL_S = 0.2
"""How often the recorder looks at the fault log's modification time."""


def _config(opts: RecorderOptions, security: Security | None = None) -> zenoh.Config:
    """The recorder's Zenoh config; ``security``: mutual TLS as its role (and its ACL, if any)."""
    for ep in [*opts.connect, *opts.listen]:
        if security is None:
            plain_endpoint(ep, "--connect" if ep in opts.connect else "--listen")
        else:
            tls_endpoint(ep, "--connect" if ep in opts.connect else "--listen", strict=True)
    conf = make_config(opts.mode, listen=opts.listen, connect=opts.connect)
    if security is not None:
        security.apply(conf)
    if opts.mode == "client" and opts.wait_s > 0:
        conf.insert_json5("connect/timeout_ms", str(int(opts.wait_s * 1000)))
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 10, "period_max_ms": 50, "period_increase_factor": 1.5}))
    return conf


def record(opts: RecorderOptions, *, stop: threading.Event | None = None,
           on_ready: Callable[[Recorder], None] | None = None,
           security: Security | None = None) -> int:
    """Record the run ``opts.run`` until SIGINT/SIGTERM (or ``stop``); returns the exit code.

    ``on_ready(recorder)`` is called once subscribed, right after ``b"R"`` went to ``ready_fd``.
    ``security``: mutual TLS (the recorder's certificate, ``tls/`` endpoints only) and, as a
    consensus peer, its access control (deepteams.common.security.recorder_access_control).

    0: the file was finished (losses, if any, are in the report); 1: Zenoh could not be opened.
    ConfigError for invalid options or scenario, LogError if ``opts.out`` cannot be created.
    Signal handlers are installed only when called from the main thread.
    """
    check_options(opts)
    if opts.mode == "client" and not opts.connect:
        raise ConfigError("connect", "client mode needs at least one router endpoint to connect to")
    conf = _config(opts, security)  # bad endpoints or certificates: ConfigError before any file
    stop = stop if stop is not None else threading.Event()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    signals = {"count": 0}

    def on_signal(signum: int, _frame: object) -> None:
        signals["count"] += 1
        stop.set()
        inbox.put(("wake", 0, "", b"", False))

    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _record(opts, conf, stop, inbox, signals, on_ready)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _record(opts: RecorderOptions, conf: zenoh.Config, stop: threading.Event,
            inbox: queue.SimpleQueue, signals: dict,
            on_ready: Callable[[Recorder], None] | None) -> int:
    history = _History(inbox.put)

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            history.live(_item(sample))

    alive_now: set[str] = set()
    listening = threading.Event()  # set once the first history query is out
    back: queue.SimpleQueue = queue.SimpleQueue()  # tokens that appeared since: (re)starts

    def on_token(sample: zenoh.Sample) -> None:
        key, alive = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
        if not alive:
            alive_now.discard(key)
        elif key not in alive_now:
            alive_now.add(key)
            if listening.is_set():
                back.put(key)
        inbox.put(("alive", time.time_ns(), key, alive, False))

    rec = open_recording(opts)
    try:
        if opts.foxglove_port is not None:
            rec.live = LiveView(opts.foxglove_port)
        try:
            session_cm = zenoh.open(conf)
        except zenoh.ZError as exc:
            print(f"deepteams record: cannot open Zenoh ({exc}); is the router at "
                  f"{', '.join(opts.connect) or '-'} up?", file=sys.stderr)
            rec.log.finish()
            rec.log.path.unlink(missing_ok=True)  # nothing recorded: leave no file in the way
            return 1
        with session_cm as session:
            keys = rec.keys
            subs = [session.declare_subscriber(keys.all, on_sample),
                    session.liveliness().declare_subscriber(keys.all_alive, on_token, history=True)]
            # Processes on other hosts stay, serving their journals, while this token is there.
            presence = session.liveliness().declare_token(keys.recorder_alive)
            # A query answered by the router after the declarations: they are in place.
            for _reply in session.liveliness().get(keys.all_alive, timeout=5.0):
                pass
            listening.set()  # a token appearing from now on may be a restart the query misses
            history.query(session, history_selector(keys.root, history_samples(opts)))
            _ready(opts)
            if on_ready is not None:
                on_ready(rec)
            rec.seed()  # the earlier segments, while the samples queue up
            watch = _FaultWatch(faults_path(opts))

            asked: dict[int, float] = {}

            def requery() -> None:
                """A restarted agent's predecessor may have published what no recorder got
                (killed while none listened), and its restart serves that from disk
                (deepteams.common.sentlog): ask it, once its token appears, if it is an agent
                already heard from (a first start has nothing to serve), at most once a second."""
                while not back.empty():
                    token = back.get()
                    who = token.rsplit("/", 1)[1]
                    try:
                        group = keys.group_of(token)  # a group's token: alive/<a>-<b>
                    except ProtocolError:
                        continue
                    if group is not None:
                        first, tree = group[0], keys.group_tree(*group)
                    elif who.isascii() and who.isdigit():
                        first, tree = int(who), keys.agent_tree(who)
                    else:
                        continue
                    if first not in rec.senders:
                        continue
                    now = time.monotonic()
                    if now - asked.get(first, -1.0) >= 1.0:
                        asked[first] = now
                        history.requery(session, f"{keys.adv(tree)}?_max={history_samples(opts)};_anyke")

            drain = _loop(rec, inbox, stop, signals, opts, watch, requery)
            if opts.mode == "client":  # False: the router closed first, and what it still held is lost
                drain["router_connected"] = bool(session.info.routers_zid())
            if (rec.senders - set(rec.reports) or not rec.complete()) \
                    and os.environ.get(JOURNAL_ENV, "1").strip() != "0":
                _settle(rec, inbox)
                drain["from_remote_journals"] = from_remote_journals(rec, session, REMOTE_JOURNALS_S)
            presence.undeclare()
            for sub in subs:
                sub.undeclare()
        history.release()  # a history query still out: what it held back is recorded all the same
        _settle(rec, inbox)  # whatever the callbacks queued before the undeclarations
        if (rec.senders - set(rec.reports) or not rec.complete()) \
                and os.environ.get(JOURNAL_ENV, "1").strip() != "0":
            drain["from_journals"] = from_journals(rec, Path(opts.out).parent)
        watch.poll(rec, force=True)
        report = rec.finish(**drain)
    finally:
        rec.log.finish()  # a no-op when finished above; else the file still gets its footer
        if rec.live is not None:
            rec.live.stop()
    if opts.state is not None:  # a supervised run: the report is a fact of the recorder's journal
        note_report(Journal(opts.state, opts.run, fresh=False), report, f"report/{opts.segment}")
    if opts.report_path is not None:
        path = Path(opts.report_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        replace_text(path, json.dumps(report, indent=1))
    return 0


REMOTE_JOURNALS_S = 30.0  # at most this long for the journals of other hosts (all of them)


SETTLE_S = 10.0
"""At most this long for what the callbacks queued at the end (a flood on the run's keys while
the subscriptions are still there would hold the recorder, and its file and report, for as
long as the flood lasts)."""


def _settle(rec: Recorder, inbox: queue.SimpleQueue, within: float = SETTLE_S) -> None:
    """What the callbacks queued so far, handled (so that it counts as held), for at most
    ``within`` seconds."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        for _ in range(BURST):
            try:
                _handle(rec, inbox.get_nowait())
            except queue.Empty:
                return


def from_remote_journals(rec: Recorder, session: zenoh.Session, timeout: float) -> dict:
    """What the run's processes on any host published and this recorder never got, asked of
    their journals over Zenoh (deepteams.common.runtime.journal_service: each process serves its
    own; across hosts they stay while this recorder's token is there): the same records as
    :func:`from_journals` takes from files, a lost process's last unconfirmed puts left out.
    Returns {"taken": n, "journals": answered, "cut": names whose answer came incomplete}."""
    from deepteams.common.runtime.journal_service import fetch_journals, held_ids

    taken, cut = 0, []
    root = rec.keys.root + "/"
    views = fetch_journals(session, rec.keys, held_ids(rec.seen.ids()), timeout)
    for name, view in sorted(views.items()):
        if not view.complete:
            cut.append(name)
        unsure = view.unconfirmed()
        for r in view.sent():
            if (r.key, r.seq) in unsure:
                continue
            if r.key.startswith(root) and not _held(rec, r.key, r.seq, r.body):
                rec.on_sample(time.time_ns(), r.key, r.body, True)
                taken += 1
    return {"taken": taken, "journals": len(views), "cut": cut}


def from_journals(rec: Recorder, run_dir: Path) -> int:
    """What the run's processes published and this recorder never got, from their journals
    (``RUN_DIR/state``, deepteams.common.runtime.journal); the number taken.

    For a recording still incomplete at its end: what a killed recorder had received but not
    written, and what was published while no recorder listened by a process killed since (its
    caches died with it), or by consensus peers that exited right after their Reports, before a
    recorder restarted late could ask them (seen: n = 20, 60 steps, the recorder killed at step
    30 and back after the last step). Copies of what it has are dropped (dedup).
    """
    taken = 0
    root = rec.keys.root + "/"
    for path in RunDir(run_dir).journals():
        view = read_journal(path, rec.keys.run)
        unsure = view.unconfirmed()  # a lost process's last puts: maybe never sent
        for r in view.sent():
            if (r.key, r.seq) in unsure:
                continue
            if r.key.startswith(root) and not _held(rec, r.key, r.seq, r.body):
                rec.on_sample(time.time_ns(), r.key, r.body, True)
                taken += 1
    return taken


def _held(rec: Recorder, key: str, seq: int, body: bytes) -> bool:
    """Whether the recording has this journaled message already: by its identity and bytes (a
    cached sample's, remembered to drop its copies) or by its key's sequence number (live
    samples of publishers without a cache are not remembered: each comes once)."""
    if rec.seen.contains(key, body):
        return True
    ch = rec.channels.get(key)
    return ch is not None and seq in ch.seqs


class _FaultWatch:
    """The fault log, read again whenever its modification time or size changes."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.stamp: tuple[int, int] | None = None
        self.next = 0.0

    def poll(self, rec: Recorder, now: float | None = None, *, force: bool = False) -> None:
        if self.path is None:
            return
        now = time.monotonic() if now is None else now
        if not force and now < self.next:
            return
        self.next = now + FAULTS_POLL_S
        try:
            st = self.path.stat()
        except OSError:
            return
        stamp = (st.st_mtime_ns, st.st_size)
        if stamp == self.stamp:
            return
        if self.path.suffix == ".jnl":  # the supervisor's journal: its fact "faults"
            entries = read_journal(self.path).fact_json("faults")
        else:
            try:
                entries = json.loads(self.path.read_text())
            except (OSError, ValueError):
                return  # mid-write cannot happen (it is replaced atomically); unreadable: next time
        self.stamp = stamp
        if isinstance(entries, list):
            rec.on_faults(time.time_ns(), entries)


def _ready(opts: RecorderOptions) -> None:
    if opts.ready_fd is None:
        return
    try:
        os.write(opts.ready_fd, b"R")
        os.close(opts.ready_fd)
    except OSError:
        # The parent that waits for b"R" is gone (it died): keep recording; its death signal
        # (SIGTERM) or a stop finishes the file as usual.
        pass


def _handle(rec: Recorder, item: tuple) -> bool:
    kind, t_ns, key, data, cached = item
    if kind == "sample":
        rec.on_sample(t_ns, key, data, cached)
    elif kind == "alive":
        rec.on_liveliness(t_ns, key, data)
    else:
        return False
    return True


_RECORDED = ("sample", "alive")


def _handle_burst(rec: Recorder, items: list[tuple]) -> None:
    """Inbox items in their order: the samples through :meth:`Recorder.on_samples` (runs of
    States at once), the tokens one by one."""
    start = 0
    for j, item in enumerate(items):
        if item[0] != "sample":
            if j > start:
                rec.on_samples(items[start:j])
            _handle(rec, item)
            start = j + 1
    if start < len(items):
        rec.on_samples(items[start:] if start else items)


def feed(rec: Recorder, items: list[tuple]) -> None:
    """Inbox items handed over as the loop does, in bursts (benchmarks/bench_recorder_offline.py)."""
    for j in range(0, len(items), BURST + 1):
        _handle_burst(rec, items[j:j + BURST + 1])


BURST = 256
"""Samples handled in a row once one arrives, before the loop's checks run again (they cost
about as much as recording a sample)."""

GATHER_S = 0.003
"""When the inbox is empty, the loop sleeps this long before it waits on it: the samples that
come meanwhile are taken with one wake of this thread instead of one each (3-6 % of the
recorder's CPU per message at n = 100, alternated with waking on each; 10 ms gained no more)."""
UNREPORTED_WAIT_S = 2.0
DRAIN_CHECK_S = 0.05  # while draining a backlog: how often to check whether it is done


def _loop(rec: Recorder, inbox: queue.SimpleQueue, stop: threading.Event, signals: dict,
          opts: RecorderOptions, watch: _FaultWatch | None = None,
          tick: Callable[[], None] | None = None) -> dict[str, Any]:
    """Record until stopped, then drain: see the module docstring. ``tick`` runs every turn."""
    last_rx = time.monotonic()
    stop_key = rec.keys.ctl("stop")
    t_stop: float | None = None
    t_done: float | None = None  # since when every sender's Report is in and complete
    next_check = 0.0
    flushed = rec.log.messages_written
    while True:
        try:
            item = inbox.get_nowait()
        except queue.Empty:
            time.sleep(GATHER_S)  # let samples gather: one wake for many, not one each
            try:
                item = inbox.get(timeout=0.05 - GATHER_S)
            except queue.Empty:
                item = None
        now = time.monotonic()
        if watch is not None:
            watch.poll(rec, now)
        if tick is not None:
            tick()
        if opts.until_stop and item is not None and item[0] == "sample" and item[2] == stop_key \
                and is_stop(item[3]):
            stop.set()  # the run's end: drain as on a signal
        if item is not None and item[0] in _RECORDED:
            last_rx = now
            burst = [item]
            for _ in range(BURST):  # what queued meanwhile, without the per-turn checks
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                if opts.until_stop and item[0] == "sample" and item[2] == stop_key and is_stop(item[3]):
                    stop.set()
                burst.append(item)
            _handle_burst(rec, burst)
        elif rec.log.messages_written != flushed:
            # Idle for 50 ms: put what is buffered on disk, so a SIGKILL during a lull loses
            # nothing (under load the writer flushes every FLUSH_INTERVAL_S by itself).
            rec.log.flush()
            flushed = rec.log.messages_written
        if t_stop is None:
            if not stop.is_set():
                continue
            t_stop = now
        if item is not None and now < next_check:
            continue  # busy draining: the checks below are O(keys), so at most every DRAIN_CHECK_S
        next_check = now + DRAIN_CHECK_S
        # Complete, and every sender heard from has reported (a Report still in flight gets up
        # to UNREPORTED_WAIT_S; a crashed sender never reports, so do not wait for it forever).
        reported = not (rec.senders - set(rec.reports))
        done = rec.complete() and (reported or now - t_stop >= UNREPORTED_WAIT_S)
        if not (done and reported):
            t_done = None  # a later Report (a restart's) counts what has not come yet
        elif t_done is None:
            t_done = now
        if done and now - last_rx >= opts.quiet_s:
            return {"drain": "complete", "drain_s": now - t_stop}
        if t_done is not None and now - t_done >= UNREPORTED_WAIT_S:
            # Everything every sender reported is in, yet samples keep coming (nothing counts
            # them: a flood on the run's keys through a router still open): do not wait for quiet.
            return {"drain": "complete, not quiet", "drain_s": now - t_stop}
        if reported and rec.reports and not done and now - last_rx >= UNREPORTED_WAIT_S \
                and now - t_stop >= UNREPORTED_WAIT_S:
            # Every sender heard from has reported, what they reported is not all in, and nothing
            # has come for UNREPORTED_WAIT_S: a sender's Report is its last message, so what is
            # missing is not on its way (it died with a killed recorder, or in a killed sender's
            # send queue). The journals may have it (after this loop); the finish timeout would
            # only wait longer (a restarted recorder waited out all 10 s of a supervised run's).
            return {"drain": "incomplete, all reported", "drain_s": now - t_stop}
        if now - t_stop >= opts.finish_timeout or signals["count"] >= 2:
            why = "timeout" if now - t_stop >= opts.finish_timeout else "second signal"
            return {"drain": why if not done else "complete, not quiet", "drain_s": now - t_stop}
