"""The journals over Zenoh (common/runtime/journal_service.py): real sessions, real journals.

Sessions live in child processes (journal_node.py: a router that serves agents' journals, a
client that serves a group's, a client that fetches, as a recorder on another host would);
this process writes the journals with :class:`Journal` and compares what the fetcher got
with the files, byte for byte, and its views with :func:`read_journal`'s.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

from deepteams.common.runtime.bus import free_endpoints
from deepteams.common.runtime.journal import SENT, START, Journal, _record, read_journal
from deepteams.common.runtime.journal_service import (
    MAX_QUERY,
    REPLY_BYTES,
    _Held,
    _parse_query,
    fetch_query,
    held_ids,
    held_runs,
    journal_access_rules,
    journal_key,
    journal_name,
    journals_selector,
    name_of,
)
from deepteams.common.wire import Keys, message_id

pytestmark = pytest.mark.processes

RUN = "jsvc"
K = Keys(RUN)
HELPER = Path(__file__).with_name("journal_node.py")
OPEN_S = 20.0
STEP_S = 15.0


class Node:
    """One session in a child process (journal_node.py), driven one JSON command at a time."""

    def __init__(self, **spec) -> None:
        self.proc = subprocess.Popen([sys.executable, str(HELPER), json.dumps({"run": RUN, **spec})],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.lines: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._read, daemon=True).start()
        line = self._next(OPEN_S)
        assert line is not None and line.startswith("OPEN"), (line, self.proc.poll())

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def _next(self, timeout: float) -> str | None:
        try:
            return self.lines.get(timeout=timeout)
        except queue.Empty:
            return None

    def cmd(self, **c):
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(c) + "\n")
        self.proc.stdin.flush()
        line = self._next(STEP_S)
        assert line is not None and line.startswith("OK "), (c.get("cmd"), line)
        return json.loads(line[3:])

    def close(self) -> None:
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:  # only our own child, by its handle
            self.proc.kill()
            self.proc.wait(timeout=15)


@pytest.fixture(scope="module")
def net():
    """A router (serving agents' journals), a client serving a group's, a fetching client."""
    (ep,) = free_endpoints(1)
    router = Node(mode="router", listen=[ep])
    nodes = [router]
    try:
        group = Node(mode="client", connect=[ep])
        nodes.append(group)
        fetcher = Node(mode="client", connect=[ep])
        nodes.append(fetcher)
        yield router, group, fetcher
    finally:
        for n in reversed(nodes):
            n.close()


def _serve(server: Node, fetcher: Node, path: Path) -> str:
    """Serve ``path`` from ``server``; return its name once the fetcher's index query sees it."""
    server.cmd(cmd="serve", path=str(path), name=None)
    name = journal_name(path)
    for _ in range(50):  # bounded: the router learns of the queryable a moment later
        if name in fetcher.cmd(cmd="index", timeout=1.0)["names"]:
            return name
        time.sleep(0.05)
    pytest.fail(f"journal {name} never answered the index query")


def _fetch(fetcher: Node, tmp: Path, held: dict[str, list[bytes]], names=None, timeout: float = 8.0):
    """What ``fetcher`` gets holding the messages ``held`` (key -> payloads)."""
    out = tmp / f"fetch-{time.monotonic_ns()}.msgpack"
    ids = {k: [list(message_id(p) or ()) for p in ps] for k, ps in held.items()}
    fetcher.cmd(cmd="fetch", held=ids, timeout=timeout, out=str(out), names=names)
    return msgpack.unpackb(out.read_bytes(), raw=False)


def _payload(key: str, seq: int, size: int = 40, stamp: int | None = None) -> bytes:
    """A message as the wire spells its header: [tag, version, sender, step, seq, stamp_ns, ...]."""
    return msgpack.packb(["S", 1, 0, seq, seq, time.time_ns() if stamp is None else stamp, key,
                          os.urandom(size)])


def _sent(records) -> list[tuple[str, int, bytes]]:
    return [(r[2], r[1], r[3]) for r in records if r[0] == SENT]


def _views_match(got: dict, path: Path) -> None:
    """The views a recorder needs, as the serving host computes them from the file."""
    view = read_journal(path, RUN)
    v = got["views"]  # the RemoteJournal's methods, in the fetching process
    assert {(k, s) for k, s in v["unconfirmed"]} == view.unconfirmed()
    assert v["killed_last"] == view.killed_last()
    assert v["per_key"] == view.per_key()
    assert v["starts"] == view.starts() and v["run"] == RUN
    assert [tuple(e) for e in v["sent"]] == _sent(got["records"])


# ----------------------------------------------------------------------------- without Zenoh
def test_held_runs_and_queries_are_checked() -> None:
    whole = [(s, 1000 + s) for s in range(1, 1001)]
    assert held_runs([]) == [] and held_runs(whole) == [1, 1000, 1001, 2000]  # 1000 held: 4 ints
    again = [(s, 5000 + s) for s in range(1, 4)]  # a sender started afresh: seqs 1.. again
    h = _Held(held_runs(whole[:10] + whole[20:] + again))
    assert h.holds(5, 1005) and not h.holds(15, 1015) and h.holds(2, 5002)
    assert not h.holds(5, 5005) and not h.holds(2, 999)  # a known seq with another stamp
    assert h.covers((21, 1000, 1021, 2000)) and not h.covers((1, 1000, 1001, 2000))
    assert h.covers((1, 3, 5001, 5003)) and not h.covers((1, 3, 6001, 6003))
    assert held_ids([("k", 1, 7), ("k", 2, 8, "x")]) == {"k": [(1, 7), (2, 8)]}
    from deepteams.common.runtime.journal import Record
    from deepteams.common.runtime.journal_service import RemoteJournal

    cut = RemoteJournal("a", [Record(SENT, s, k, b"") for k, s in (("x", 1), ("x", 2), ("y", 1))],
                        None, complete=False)  # an answer without its end: nothing sure of the last
    assert cut.unconfirmed() == {("x", 2), ("y", 1)} and cut.per_key() == {} and not cut.complete
    op, held = _parse_query(fetch_query({"k": whole[:3]}))
    assert op == "fetch" and held["k"].holds(2, 1002) and not held["k"].holds(4, 1004)
    assert _parse_query(None)[0] == "index"
    for bad in (b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": 2}),
                msgpack.packb({"v": 1, "op": "drop"}),
                msgpack.packb({"v": 1, "op": "fetch", "held": {"k": [3, 1, 0, 0]}}),
                msgpack.packb({"v": 1, "op": "fetch", "held": {"k": [1, 2, 9, 8]}}),
                msgpack.packb({"v": 1, "op": "fetch", "held": {"k": [1, 2]}}),
                msgpack.packb({"v": 1, "op": "fetch", "held": {"k": ["a", "b", 1, 2]}}),
                msgpack.packb({"v": 1, "op": "fetch", "held": [1]}),
                b"\x00" * (MAX_QUERY + 1)):
        with pytest.raises(ValueError):
            _parse_query(bad)
    assert journal_key(K, "agents-0-499") == f"deepteams/{RUN}/@journal/agents-0-499"
    assert name_of(K, journal_key(K, "server")) == "server" and name_of(K, f"{K.root}/agent/1") is None
    for bad_name in ("a/b", "*", "@x", "", "a b"):
        with pytest.raises(ValueError):
            journal_key(K, bad_name)


def test_access_rules_let_only_the_recorder_query() -> None:
    from deepteams.common.security.acl import _Acl

    acl = _Acl()
    journal_access_rules(acl, K, {"agent-3": ["agent-3"], "group-0-499": ["agents-0-499"]}, True)
    rules = {(sub, r["flows"][0], m, k)
             for p in acl.policies for r in acl.rules if r["id"] in p["rules"]
             for sub in p["subjects"] for m in r["messages"] for k in r["key_exprs"]}
    own = journal_key(K, "agent-3")
    assert ("cn:agent-3", "ingress", "declare_queryable", own) in rules
    assert ("cn:agent-3", "ingress", "reply", own) in rules
    assert ("cn:agent-3", "egress", "query", journals_selector(K)) in rules
    assert not any(s == "cn:agent-3" and f == "ingress" and m == "query" for s, f, m, _ in rules)
    assert not any(s == "cn:agent-3" and k == journal_key(K, "agents-0-499") for s, _, _, k in rules)
    assert ("cn:recorder", "ingress", "query", journals_selector(K)) in rules
    assert ("cn:recorder", "egress", "reply", journals_selector(K)) in rules
    assert not any(s == "cn:recorder" and f == "ingress" and m != "query" for s, f, m, _ in rules)


class _Bytes:
    def __init__(self, b: bytes) -> None:
        self.b = b

    def to_bytes(self) -> bytes:
        return self.b


class _Query:
    """What the worker uses of a zenoh.Query (``fail``: its reply raises)."""

    def __init__(self, payload: bytes | None, fail: Exception | None = None) -> None:
        self.payload = None if payload is None else _Bytes(payload)
        self.fail, self.replies, self.errors, self.dropped = fail, [], [], threading.Event()

    def reply(self, key: str, payload: bytes, **_kw) -> None:
        if self.fail is not None:
            raise self.fail
        self.replies.append(msgpack.unpackb(payload, raw=False))

    def reply_err(self, text: str) -> None:
        self.errors.append(text)

    def drop(self) -> None:
        self.dropped.set()


def test_the_worker_refuses_a_flood_and_survives_what_a_reply_raises(tmp_path: Path) -> None:
    from deepteams.common.runtime.journal_service import PENDING, JournalService

    path = tmp_path / "agent-5.jnl"
    j = Journal(path, RUN)
    j.sent(K.state(5), 1, _payload(K.state(5), 1))
    j.close()
    svc = JournalService(journal_key(K, "agent-5"), "agent-5", path, RUN)
    flood = [_Query(None) for _ in range(PENDING + 3)]
    for q in flood:  # as Zenoh's thread would: none of these calls waits for the file
        svc._on_query(q)
    assert [q.errors for q in flood[PENDING:]] == [["journal agent-5: busy"]] * 3
    assert all(q.dropped.is_set() for q in flood[PENDING:]) and svc.refused == 3
    svc._worker = threading.Thread(target=svc._work, daemon=True)
    svc._worker.start()
    assert all(q.dropped.wait(10) for q in flood)  # answered, each query then dropped
    boom = _Query(fetch_query({}), fail=RuntimeError("boom"))
    after = _Query(fetch_query({}))
    svc._on_query(boom)
    svc._on_query(after)
    assert after.dropped.wait(10)
    assert [q.replies[0]["t"] for q in flood[:PENDING]] == ["index"] * PENDING
    assert boom.errors == ["journal agent-5: RuntimeError: boom"] and svc._worker.is_alive()
    assert [r["t"] for r in after.replies] == ["part", "end"] and after.replies[1]["records"] == 2
    svc.undeclare()
    assert svc._worker is None


# ----------------------------------------------------------------------------- over Zenoh
def test_a_recorder_gets_exactly_the_records_it_lacks(net, tmp_path: Path) -> None:
    router, _, fetcher = net
    state, report, reg = K.state(0), K.report(0), K.register(0)
    path = tmp_path / "agent-0.jnl"
    j = Journal(path, RUN)
    sent = []
    for s in range(1, 1001):
        j.fact("aggregate", b"x" * 8)  # facts are not served
        p = _payload(state, s)
        j.sent(state, s, p)
        sent.append((state, s, p))
    reg_now = [_payload(reg, s) for s in (1, 2)]
    for s, p in enumerate(reg_now, 1):
        j.sent(reg, s, p)
        sent.append((reg, s, p))
    j.sent(K.event(0), 1, b"no header")  # no identity: always taken, as from_journals does
    sent.append((K.event(0), 1, b"no header"))
    sent.append((report, 1, _payload(report, 1)))
    j.sent(*sent[-1])
    j.close()
    whole = tmp_path / "agent-1.jnl"  # a journal the recorder holds whole: fetched not at all
    j1 = Journal(whole, RUN)
    ones = [_payload(K.state(1), s) for s in range(1, 6)]
    for s, p in enumerate(ones, 1):
        j1.sent(K.state(1), s, p)
    j1.close()
    afresh = tmp_path / "agent-2.jnl"  # numbered 1.. as what the recorder holds, other stamps
    j2 = Journal(afresh, RUN)
    twos = [_payload(K.state(2), s) for s in range(1, 6)]
    for s, p in enumerate(twos, 1):
        j2.sent(K.state(2), s, p)
    j2.close()
    name = _serve(router, fetcher, path)
    _serve(router, fetcher, whole)
    _serve(router, fetcher, afresh)
    before = router.cmd(cmd="stats")
    kept = {s for s in range(1, 1001) if s % 3 and not 400 <= s <= 450}
    # The recorder holds most states, agent 1's whole, and a register 1, 2 of an earlier
    # incarnation numbered from 1 (other stamps): not the journal's, which it lacks.
    held = {state: [p for k, s, p in sent if k == state and s in kept], K.state(1): ones,
            reg: [_payload(reg, s, stamp=s) for s in (1, 2)],
            K.state(2): [_payload(K.state(2), s, stamp=s) for s in range(1, 6)]}
    got = _fetch(fetcher, tmp_path, held)
    mine = got[name]
    assert mine["complete"] and mine["error"] is None
    want = [(k, s, p) for k, s, p in sent if not (k == state and s in kept)]
    assert _sent(mine["records"]) == want  # exactly the missing ones, in order, byte for byte
    assert [r[0] for r in mine["records"]].count(START) == 1
    _views_match(mine, path)
    assert got["agent-1"]["complete"] and got["agent-1"]["records"] == []
    assert _sent(got["agent-2"]["records"]) == [(K.state(2), s, p) for s, p in enumerate(twos, 1)]
    after = router.cmd(cmd="stats")
    assert after["agent-1"][0] == before["agent-1"][0] + 1  # its index only, no fetch


def test_a_big_group_journal_comes_in_several_replies(net, tmp_path: Path) -> None:
    _, group, fetcher = net
    a, b = 0, 4999
    path = tmp_path / f"agents-{a}-{b}.jnl"
    j = Journal(path, RUN)
    sent = [(K.group_register(a, b), 1, _payload(K.group_register(a, b), 1, 5000))]
    j.sent(*sent[0])
    for t in range(1, 21):  # T = 20 steps of a 5000-agent batch (~80 KB each)
        sent.append((K.batch(a, b), t, _payload(K.batch(a, b), t, 80_000)))
        j.sent(*sent[-1])
    sent.append((K.group_report(a, b), 1, _payload(K.group_report(a, b), 1, 300)))
    j.sent(*sent[-1])
    j.close()
    name = _serve(group, fetcher, path)
    got = _fetch(fetcher, tmp_path, {}, names=[name])[name]
    assert got["complete"], got["error"]
    # Split (1.6 MB in replies of about REPLY_BYTES = 256 KiB: 7), and put back together.
    assert REPLY_BYTES == 256 * 1024 and got["meta"]["parts"] >= 6
    assert _sent(got["records"]) == sent
    _views_match(got, path)
    first_ten = [p for k, t, p in sent if k == K.batch(a, b) and t <= 10]
    half = _fetch(fetcher, tmp_path, {K.batch(a, b): first_ten}, names=[name])[name]
    assert _sent(half["records"]) == [e for e in sent if not (e[0] == K.batch(a, b) and e[1] <= 10)]


_WRITER = """
import sys, time
from deepteams.common.runtime.journal import Journal
path, run, key = sys.argv[1:4]
j = Journal(path, run)
s = 0
while True:
    s += 1
    j.sent(key, s, ("%s#%d#" % (key, s)).encode() * 10)
    if s == 50:
        print("50", flush=True)
    time.sleep(0.001)
"""


def test_a_killed_and_restarted_writers_file_is_served_whole(net, tmp_path: Path) -> None:
    router, _, fetcher = net
    key = K.state(7)
    path = tmp_path / "agent-7.jnl"
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), RUN, key],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout is not None and writer.stdout.readline().strip() == "50"
    finally:
        writer.send_signal(signal.SIGKILL)  # our own child, by its handle
        writer.wait(timeout=15)
    name = _serve(router, fetcher, path)
    first = _fetch(fetcher, tmp_path, {}, names=[name])[name]
    killed = read_journal(path, RUN)
    assert _sent(first["records"]) == [(r.key, r.seq, r.body) for r in killed.sent()]
    assert {(k, s) for k, s in first["meta"]["unconfirmed"]} == killed.unconfirmed() != set()
    # What from_journals would take (a lost process's last put left out), from the wire and
    # from the disk: the same.
    unsure = {(k, s) for k, s in first["meta"]["unconfirmed"]}
    taken = [(k, s, p) for k, s, p in _sent(first["records"]) if (k, s) not in unsure]
    assert taken == [(r.key, r.seq, r.body) for r in killed.sent()
                     if (r.key, r.seq) not in killed.unconfirmed()]
    # The restart continues the numbering in the same file; the server reads it at each query.
    last = max(r.seq for r in killed.sent())
    j = Journal(path, RUN, fresh=False)
    for s in range(last + 1, last + 6):
        j.sent(key, s, b"after %d" % s)
    j.sent(K.report(7), 1, b"report")
    j.close()
    whole = _fetch(fetcher, tmp_path, {}, names=[name])[name]
    view = read_journal(path, RUN)
    assert whole["complete"] and view.starts() == 2 == whole["meta"]["starts"]
    assert _sent(whole["records"]) == [(r.key, r.seq, r.body) for r in view.sent()]
    assert [r[0] for r in whole["records"]].count(START) == 2
    _views_match(whole, path)
    assert whole["meta"]["killed_last"] == {key: [last]} and whole["meta"]["unconfirmed"] == []


def test_malformed_queries_are_refused_and_serving_goes_on(net, tmp_path: Path) -> None:
    router, _, fetcher = net
    path = tmp_path / "agent-9.jnl"
    j = Journal(path, RUN)
    j.sent(K.state(9), 1, _fixed(K.state(9), 1))
    j.close()
    name = _serve(router, fetcher, path)
    sel = journal_key(K, name)
    bad = [b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": 7}),
           msgpack.packb({"v": 1, "op": "fetch", "held": {"k": [5, 1]}}),
           msgpack.packb({"v": 1, "op": "fetch", "held": "all"}), os.urandom(MAX_QUERY + 10)]
    for payload in bad:
        got = fetcher.cmd(cmd="raw", selector=sel, payload=payload.hex(), timeout=3.0)
        assert got["ok"] == [] and len(got["err"]) == 1 and got["err"][0].startswith(f"journal {name}:"), got
    assert fetcher.cmd(cmd="raw", selector=sel, payload=None, timeout=3.0) == {"ok": ["index"], "err": []}
    after = _fetch(fetcher, tmp_path, {}, names=[name])[name]
    assert after["complete"] and _sent(after["records"]) == [(K.state(9), 1, _fixed(K.state(9), 1))]
    served, refused = router.cmd(cmd="stats")[name]
    assert refused == 0 and served >= len(bad) + 2  # an error reply is an answer, not a failure


def _fixed(key: str, seq: int) -> bytes:
    """A message whose bytes the test can spell again."""
    return msgpack.packb(["S", 1, 0, seq, seq, 1_000_000 + seq, key, b"w%d" % seq])


def test_a_torn_tail_ends_what_is_served(net, tmp_path: Path) -> None:
    router, _, fetcher = net
    key = K.state(11)
    path = tmp_path / "agent-11.jnl"
    j = Journal(path, RUN)
    for s in range(1, 4):
        j.sent(key, s, _fixed(key, s))
    j.close()
    rec4 = _record(SENT, 4, key.encode(), _fixed(key, 4))  # the next record, written in two pieces
    with open(path, "ab") as f:
        f.write(rec4[:25])  # the writer is mid-record
    name = _serve(router, fetcher, path)
    torn = _fetch(fetcher, tmp_path, {}, names=[name])[name]
    assert torn["complete"] and [s for _, s, _ in _sent(torn["records"])] == [1, 2, 3]
    with open(path, "ab") as f:
        f.write(rec4[25:])  # ... and its write completes
    first = [_fixed(key, s) for s in (1, 2, 3)]
    done = _fetch(fetcher, tmp_path, {key: first}, names=[name])[name]
    assert _sent(done["records"]) == [(key, 4, _fixed(key, 4))]
    # A writer going on during the queries: each answer is a whole prefix of the journal.
    stop, wrote = threading.Event(), [4]

    def write() -> None:
        jw = Journal(path, RUN, fresh=False)
        while not stop.is_set() and wrote[0] < 20_000:
            wrote[0] += 1
            jw.sent(key, wrote[0], _fixed(key, wrote[0]))
        jw.close()

    t = threading.Thread(target=write)
    t.start()
    try:
        sizes = []
        for _ in range(3):
            got = _fetch(fetcher, tmp_path, {key: first + [_fixed(key, 4)]}, names=[name])[name]
            seqs = [s for _, s, _ in _sent(got["records"])]
            assert got["complete"] and seqs == list(range(5, 5 + len(seqs)))
            assert all(p == _fixed(key, s) for _, s, p in _sent(got["records"]))
            sizes.append(len(seqs))
    finally:
        stop.set()
        t.join(30)
    assert sizes == sorted(sizes) and sizes[-1] <= wrote[0] - 4


def test_two_servers_of_one_name_give_one_answer(net, tmp_path: Path) -> None:
    """A process and its restart serving one journal for a moment: one answer is kept whole."""
    router, group, fetcher = net
    path = tmp_path / "agent-13.jnl"
    j = Journal(path, RUN)
    sent = [(K.state(13), s, _payload(K.state(13), s, 120_000)) for s in range(1, 9)]
    for e in sent:
        j.sent(*e)
    j.close()
    name = _serve(router, fetcher, path)
    group.cmd(cmd="serve", path=str(path), name=None)
    for _ in range(50):  # bounded: until both answer the index query
        if fetcher.cmd(cmd="index", timeout=1.0)["names"].count(name) == 2:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the second server never answered")
    one = _fetch(fetcher, tmp_path, {}, names=[name])[name]
    assert one["complete"] and _sent(one["records"]) == sent


# ----------------------------------------------------------------------------- access control
N_SEC = 4


def _with_journal_rules(block: dict, senders: dict[str, list[str]]) -> dict:
    """``block`` (router_access_control's) and journal_access_rules' rules, as acl.py would."""
    from deepteams.common.security.acl import _Acl

    extra = _Acl()
    journal_access_rules(extra, K, senders, True)
    have = {s["id"] for s in block["subjects"]}
    for r in extra.rules:
        r["id"] = "journal:" + r["id"]
    for p in extra.policies:
        p["id"], p["rules"] = "journal:" + p["id"], ["journal:" + x for x in p["rules"]]
    return {**block, "rules": block["rules"] + extra.rules,
            "subjects": block["subjects"] + [s for s in extra.subjects if s["id"] not in have],
            "policies": block["policies"] + extra.policies}


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    from deepteams.agents.cli import main

    d = tmp_path_factory.mktemp("jsec") / "certs"
    assert main(["certs", str(d), "--n", str(N_SEC)]) == 0
    return d


@pytest.mark.parametrize("defended", [True, False], ids=["defended", "undefended"])
def test_only_the_recorder_reads_journals_and_nobody_serves_anothers(certs, tmp_path: Path,
                                                                    defended: bool) -> None:
    from deepteams.common.security import router_access_control, tls_endpoint

    (ep,) = [tls_endpoint(e) for e in free_endpoints(1)]
    real, forged = tmp_path / "agent-1.jnl", tmp_path / "forged" / "agent-1.jnl"
    own = tmp_path / "agent-2.jnl"
    for path, body in ((real, b"genuine"), (forged, b"forged"), (own, b"two")):
        j = Journal(path, RUN)
        j.sent(K.state(1), 1, body)
        j.close()
    acl = _with_journal_rules(router_access_control(RUN, N_SEC),
                              {f"agent-{i}": [f"agent-{i}"] for i in range(N_SEC)})
    sec = {"certs": str(certs)}
    nodes = [Node(mode="router", listen=[ep], role="server", acl=acl if defended else None, **sec)]
    try:
        owner = Node(mode="client", connect=[ep], role="agent-1", **sec)
        nodes.append(owner)
        forger = Node(mode="client", connect=[ep], role="agent-2", **sec)
        nodes.append(forger)
        recorder = Node(mode="client", connect=[ep], role="recorder", **sec)
        nodes.append(recorder)
        owner.cmd(cmd="serve", path=str(real), name=None)
        forger.cmd(cmd="serve", path=str(forged), name=None)  # agent-2 serving agent 1's journal
        forger.cmd(cmd="serve", path=str(own), name=None)  # ... then its own, declared after it
        for _ in range(60):  # bounded: the router learns of the queryables a moment later
            names = recorder.cmd(cmd="index", timeout=1.0)["names"]
            if "agent-2" in names and names.count("agent-1") >= 1 + (not defended):
                break
            time.sleep(0.05)
        # agent-2's own journal is seen, so its forgery, declared before, would be too.
        assert names == ["agent-1", "agent-2"] if defended else ["agent-1", "agent-1", "agent-2"], names
        fetched = _fetch(recorder, tmp_path, {})["agent-1"]
        assert fetched["complete"]
        if defended:
            assert _sent(fetched["records"]) == [(K.state(1), 1, b"genuine")]
        # What only the recorder may ask, by an agent: its own (forged) queryable answers inside
        # its session, agent 1's never reaches it (a query that completed, after the recorder's).
        stolen = forger.cmd(cmd="raw", selector=journal_key(K, "agent-1"), payload=None, timeout=1.0)
        everything = forger.cmd(cmd="raw", selector=journals_selector(K), payload=None, timeout=1.0)
    finally:
        for n in reversed(nodes):
            n.close()
    if defended:  # its own two queryables answer it inside its session, no one else's
        assert len(stolen["ok"]) == 1 and len(everything["ok"]) == 2, (stolen, everything)
    else:  # the same queries, undefended: an agent reads another's journal
        assert len(stolen["ok"]) == 2 and len(everything["ok"]) == 3, (stolen, everything)
