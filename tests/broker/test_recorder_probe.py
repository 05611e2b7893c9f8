"""A hostile probe of the recorder (its second): what one process can put on its own keys, or
one odd message, must not change what the recording says of the others or stop it drawing.

Real recorder (open_recording, every channel), genuine traffic from the in-process simulator,
fed as its loop does (loop.feed), the file read back. Each case was first shown to do harm on
the code before (as noted)."""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path

import pytest
from broker_procs import cloud_points, simulated_samples

from deepteams.broker.recording import loop as rloop
from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    PLOT_COST_TOPIC,
    SCENE_TOPIC,
    SWARM_TOPIC,
    TRAILS_TOPIC,
)
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.reader import read_messages, read_metadata
from deepteams.broker.replay import iter_raw
from deepteams.common.model.scenario import load
from deepteams.common.runtime.journal import Journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.wire import Deep, Event, Keys, Report, State, decode, encode

# A flood thread for a second: not beside the runs of many processes.
pytestmark = pytest.mark.processes

KEYS = Keys("probe")


def _scenario(n: int = 4, T: int = 3):
    return load("example1-constrained", overrides={"team.n": n, "team.T": T})


def _open(path: Path, sc):
    if sc is None:  # `deepteams record` without --scenario
        return open_recording(RecorderOptions(run=KEYS.run, connect=[], out=path, faults=False))
    return open_recording(RecorderOptions(run=KEYS.run, connect=[], out=path, scenario_text=sc.source,
                                          scenario_name=sc.name, overrides={"team.n": sc.n, "team.T": sc.T},
                                          faults=False))


def _count(path: Path, *topics: str) -> dict[str, int]:
    return {t: sum(1 for _ in read_messages(path, topics=[t])) for t in topics}


def _record(path: Path, sc, items: list[tuple], tokens: tuple[str, ...] = ()) -> dict:
    rec = _open(path, sc)
    for key in tokens:
        rec.on_liveliness(1_600_000_000_000_000_000, key, True)
    rloop.feed(rec, items)
    return rec.finish()


def _items(pairs) -> list[tuple]:
    return [("sample", 1_800_000_000_000_000_000 + 1000 * j, key, payload, False)
            for j, (key, payload) in enumerate(pairs)]


def test_a_state_or_report_on_an_unknown_key_does_not_stand_for_another_agent(tmp_path: Path) -> None:
    """Under access control agent 3 may put anywhere below agent/3/: a State there claiming to
    be agent 1 was drawn as agent 1 (at 999, 999), and a Report claiming to be agent 1 replaced
    agent 1's (its published counts gone). Now kept on its channels, not drawn, not counted."""
    sc = _scenario()
    _, samples = simulated_samples(sc, KEYS)
    genuine = _record(tmp_path / "genuine.mcap", sc, _items(samples))
    last_deep = max(j for j, (key, _) in enumerate(samples) if key == KEYS.deep)
    forged = [("deepteams/probe/agent/3/x", encode(State(1, sc.T - 1, 1, 5, x=(999.0, 999.0),
                                                         contrib=(999.0, 999.0), u_prev=(0.0, 0.0)))),
              ("deepteams/probe/agent/3/y", encode(Report(1, -1, 9, 9, per_key=json.dumps({}))))]
    report = _record(tmp_path / "forged.mcap", sc, _items(samples[:last_deep] + forged[:1]
                                                          + samples[last_deep:] + forged[1:]))
    assert report["complete"] and genuine["complete"]
    state1 = KEYS.state(1)
    assert report["channels"][state1]["published"] == genuine["channels"][state1]["published"] == sc.T
    last = [cloud_points(m.message)["xyz"][1].tolist() for m in read_messages(tmp_path / "forged.mcap",
                                                                              topics=[SWARM_TOPIC])][-1]
    want = [cloud_points(m.message)["xyz"][1].tolist() for m in read_messages(tmp_path / "genuine.mcap",
                                                                              topics=[SWARM_TOPIC])][-1]
    assert last == want
    kept = {m.topic for m in read_messages(tmp_path / "forged.mcap")}
    assert {"deepteams/probe/agent/3/x", "raw/deepteams/probe/agent/3/x"} <= kept  # still recorded
    # analyze too (it took the forged Report for agent 1's, and, ranked by seq, even before it)
    from deepteams.broker.analysis import analyze

    for order in (samples[:last_deep] + forged[:1] + samples[last_deep:] + forged[1:], forged + samples):
        _record(tmp_path / "o.mcap", sc, _items(order))
        assert analyze(tmp_path / "o.mcap")["published"].get(state1) == sc.T
        (tmp_path / "o.mcap").unlink()


def test_another_message_type_on_a_key_is_malformed_not_written_under_its_schema(tmp_path: Path) -> None:
    """A key of no known type takes the type of its first message, a token's key is the token's
    channel: a Deep after an Event on agent/3/extra, and a State put on alive/2, were written as
    JSON under the other type's schema (viewers and readers decode a channel by its schema)."""
    from mcap.reader import make_reader

    sc = _scenario()
    extra = "deepteams/probe/agent/3/extra"
    items = _items([
        (extra, encode(Event(3, 0, 1, 5, kind="x", text="hi"))),
        (extra, encode(Deep(3, 0, 2, 6, xbar=(1.0, 2.0), X=(1.0, 2.0), s=(0.0, 0.0), live=4))),
        (KEYS.alive(2), encode(State(2, 0, 1, 7, x=(1.0, 2.0), contrib=(1.0, 2.0), u_prev=(0.0, 0.0)))),
    ])
    report = _record(tmp_path / "t.mcap", sc, items, tokens=(KEYS.alive(2),))
    assert report["totals"]["malformed"] == 2
    with open(tmp_path / "t.mcap", "rb") as f:
        got = [(ch.topic, schema.name, json.loads(m.data)) for schema, ch, m in
               make_reader(f).iter_messages(topics=[extra, KEYS.alive(2)])]
    by_topic = {t: (name, message) for t, name, message in got}
    assert len(got) == 2 and set(by_topic) == {extra, KEYS.alive(2)}
    assert by_topic[extra][0] == "deepteams.wire.Event" and by_topic[extra][1]["type"] == "Event"
    assert by_topic[KEYS.alive(2)] == ("deepteams.Liveliness", {"key": KEYS.alive(2), "alive": True})
    raw = [m.message for m in read_messages(tmp_path / "t.mcap", topics=["raw/" + extra])]
    assert len(raw) == 2  # both kept, as they came


def _deeps_first(samples: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """Each step's Deep before the step's States (another path through the router): the States
    then complete the step's scene and its cost."""
    out, states = [], []
    for key, payload in samples:
        if key.endswith("/state"):
            states.append((key, payload))
        elif key == KEYS.deep:
            out += [(key, payload)] + states
            states = []
        else:
            out.append((key, payload))
    return out + states


def test_one_state_too_large_for_the_cost_costs_the_cost_plot_not_the_scenes(tmp_path: Path) -> None:
    """Agent 0's State of step 1 at 1e200 (finite, as decoded): its cost overflowed, the team
    cost stayed infinite, and every later step's cost message failed and took the step's scene
    and cloud with it (8 steps: 2 scenes of 8). Now the scenes are all drawn, the team cost is
    plotted up to that step and the log says so once."""
    sc = _scenario(4, 8)
    _, samples = simulated_samples(sc, KEYS)
    hostile = []
    for key, payload in _deeps_first(samples):
        m = decode(payload)
        if key == KEYS.state(0) and m.step == 1:
            payload = encode(State(0, 1, m.seq, m.stamp_ns, x=(1e200, 1e200), contrib=(1e200, 1e200),
                                   u_prev=m.u_prev))
        hostile.append((key, payload))
    genuine = _record(tmp_path / "genuine.mcap", sc, _items(_deeps_first(samples)))
    report = _record(tmp_path / "huge.mcap", sc, _items(hostile))
    want = _count(tmp_path / "genuine.mcap", SCENE_TOPIC, SWARM_TOPIC, PLOT_COST_TOPIC)
    got = _count(tmp_path / "huge.mcap", SCENE_TOPIC, SWARM_TOPIC, PLOT_COST_TOPIC)
    assert want == {SCENE_TOPIC: 8, SWARM_TOPIC: 8, PLOT_COST_TOPIC: 8} and genuine["complete"]
    assert got[SCENE_TOPIC] == got[SWARM_TOPIC] == 8 and got[PLOT_COST_TOPIC] == 1, got
    assert report["totals"]["derived_errors"] == 0 and report["complete"], report["totals"]
    lines = [m.message["message"] for m in read_messages(tmp_path / "huge.mcap", topics=[LOG_TOPIC])]
    assert sum("team cost is not finite from step 1" in line for line in lines) == 1, lines


def test_a_state_for_a_step_outside_the_run_is_recorded_not_drawn(tmp_path: Path) -> None:
    """A State of step 10**9 updated the agent's latest state and its trail (at 555, 555)."""
    sc = _scenario(4, 6)
    _, samples = simulated_samples(sc, KEYS)
    j = next(j for j, (key, _) in enumerate(samples) if key == KEYS.deep)
    far = (KEYS.state(0), encode(State(0, 10**9, 99, 5, x=(555.0, 555.0), contrib=(555.0, 555.0),
                                       u_prev=(0.0, 0.0))))
    report = _record(tmp_path / "far.mcap", sc, _items(samples[:j] + [far] + samples[j:]))
    assert report["channels"][KEYS.state(0)]["written"] == sc.T + 1  # recorded
    drawn = []
    for m in read_messages(tmp_path / "far.mcap", topics=[TRAILS_TOPIC, SWARM_TOPIC]):
        if m.topic == SWARM_TOPIC:
            drawn.append(cloud_points(m.message)["xyz"][0].tolist()[:2])
        else:
            trail = next(e for e in m.message["entities"] if e["id"] == "trail/0")
            drawn += [[p["x"], p["y"]] for line in trail["lines"] for p in line["points"]]
    assert drawn and [555.0, 555.0] not in drawn


def test_without_a_scenario_a_huge_agent_id_is_not_drawn_and_the_file_is_finished(tmp_path: Path) -> None:
    """Without --scenario the recorder's tables grow with the ids seen: agent 2**40 asked for
    16 TiB, and the MemoryError ended the recorder (its report never written)."""
    big = 2**40
    items = _items([(KEYS.state(big), encode(State(big, 0, 1, 5, x=(1.0, 2.0), contrib=(1.0, 2.0),
                                                   u_prev=(0.0, 0.0)))),
                    (KEYS.state(3), encode(State(3, 0, 1, 6, x=(0.5, 0.5), contrib=(0.5, 0.5),
                                                 u_prev=(0.0, 0.0)))),
                    (KEYS.deep, encode(Deep(-1, 0, 1, 7, xbar=(0.1, 0.2), X=(0.1, 0.2), s=(0.0, 0.0),
                                            live=2)))])
    report = _record(tmp_path / "big.mcap", None, items)
    assert report["totals"]["written"] == 3
    assert "deepteams.recorder" in read_metadata(tmp_path / "big.mcap")  # the report, in the file
    clouds = [cloud_points(m.message) for m in read_messages(tmp_path / "big.mcap", topics=[SWARM_TOPIC])]
    assert clouds and clouds[-1]["xyz"][3].tolist()[:2] == [0.5, 0.5]  # the others still drawn


def test_journals_with_publisher_caches_off_add_only_what_is_missing(tmp_path: Path) -> None:
    """With caches off (DEEPTEAMS_PUBLISHER_CACHE=0) live samples are not remembered, so at an
    incomplete end the journals' every record looked missing: 25 written of 24 received + 1
    missing became 49, each message twice."""
    sc = _scenario(4, 3)
    _, samples = simulated_samples(sc, KEYS)
    journals: dict[int, Journal] = {}
    for key, payload in samples:  # what each sender journals as it puts
        m = decode(payload)
        if m.sender not in journals:
            journals[m.sender] = Journal(RunDir(tmp_path).state / f"p{m.sender}.jnl", KEYS.run)
        journals[m.sender].sent(key, m.seq, payload)
    for j in journals.values():
        j.close()
    lost = KEYS.report(3)  # agent 3's Report never came (killed at the very end)
    rec = _open(tmp_path / "run.mcap", sc)
    rloop.feed(rec, _items([(k, p) for k, p in samples if k != lost]))
    taken = rloop.from_journals(rec, tmp_path)
    report = rec.finish()
    assert taken == 1 and report["complete"], (taken, report["totals"])
    raw = [s.payload for s in iter_raw(tmp_path / "run.mcap", dedup=False) if s.payload is not None]
    assert len(raw) == len(set(raw)) == len(samples)


def test_the_end_of_a_recording_is_not_held_by_a_flood(tmp_path: Path) -> None:
    """At the end the recorder takes what its callbacks queued, its subscriptions still there:
    a flood on the run's keys held it (and its file and report) for as long as the flood lasted
    (19.5 s for an 8 s one). Now that takes at most its bound, here 0.5 s, flood or not."""
    rec = _open(tmp_path / "flood.mcap", _scenario())
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    junk = ("sample", 10**18, "deepteams/probe/agent/3/x", b"\xc1", False)
    done, flooding = threading.Event(), threading.Event()

    def flood() -> None:  # as callbacks would queue a publisher's junk, for at most 30 s
        flooding.set()
        end = time.monotonic() + 30.0
        while not done.is_set() and time.monotonic() < end:
            for _ in range(2000):
                inbox.put(junk)
            time.sleep(0.001)
        flooding.clear()

    t = threading.Thread(target=flood)
    t.start()
    try:
        assert flooding.wait(10.0)
        rloop._settle(rec, inbox, within=0.5)
        still = flooding.is_set()  # returned while the flood went on
    finally:
        done.set()
        t.join()
    assert still
    rec.finish()


def test_a_killed_agents_report_taken_after_its_restarts_does_not_replace_the_restarts_counts(
        tmp_path: Path) -> None:
    """Agent 1 killed right after its Report (seq 1, counting that Report once); its restart
    numbers on from its journal and reports again (seq 2, both Reports counted). The recorder
    got the restart's live and its predecessor's from the journal at the end (test_faults'
    late-recorder run, 1 in about 5 to 25 runs): the last one to arrive was taken as the
    sender's, so 'published' was one short of 'written' (13506 against 13552 when the restart
    had rounds to repeat), in the recorder's report and in analyze."""
    sc = _scenario()
    _, pairs = simulated_samples(sc, KEYS)
    j = next(j for j, (key, _) in enumerate(pairs) if key == KEYS.report(1))
    first = decode(pairs[j][1])
    counts = json.loads(first.per_key)
    counts[KEYS.report(1)] = 2
    restart = Report(1, -1, first.seq + 1, first.stamp_ns + 10**9, per_key=json.dumps(counts))
    late = pairs[:j] + pairs[j + 1:] + [(KEYS.report(1), encode(restart)), pairs[j]]
    rep = _record(tmp_path / "r.mcap", sc, _items(late))
    t = rep["totals"]
    assert rep["complete"] and t["written"] == len(late) == t["published"], t
    assert rep["channels"][KEYS.report(1)]["published"] == 2
    from deepteams.broker.analysis import analyze

    res = analyze(tmp_path / "r.mcap")
    assert res["messages"] == len(late) == sum(res["published"].values()), res["published"]


def test_a_recording_that_is_no_longer_complete_is_not_ended_as_complete(tmp_path: Path) -> None:
    """Draining: every Report in and complete, samples still coming (not quiet), then a restart's
    Report that counts one more State. The moment "every Report in and complete" was never
    reset: 2 s after it the loop ended as "complete, not quiet" on a recording that was not,
    before the State came. Now it ends when the State is in (sent 3 s after the Report)."""
    sc = _scenario()
    _, pairs = simulated_samples(sc, KEYS)
    j = next(j for j, (key, _) in enumerate(pairs) if key == KEYS.report(1))
    first = decode(pairs[j][1])
    counts = json.loads(first.per_key)
    last = next(decode(p) for key, p in reversed(pairs) if key == KEYS.state(1))
    counts[KEYS.state(1)] += 1
    counts[KEYS.report(1)] = 2
    restart = Report(1, -1, first.seq + 1, first.stamp_ns + 10**9, per_key=json.dumps(counts))
    extra = State(1, last.step, last.seq + 1, last.stamp_ns + 10**9, x=last.x, contrib=last.contrib,
                  u_prev=last.u_prev)
    rec = _open(tmp_path / "r.mcap", sc)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    for item in _items(pairs):
        inbox.put(item)
    stop, done = threading.Event(), threading.Event()
    stop.set()  # draining from the start
    junk = ("sample", 10**18, "deepteams/probe/agent/3/x", b"\xc1", False)

    def feed() -> None:  # samples keep coming (never quiet); the restart's Report, its State later
        t0 = time.monotonic()
        sent = 0
        while not done.is_set() and time.monotonic() - t0 < 30.0:
            inbox.put(junk)
            if sent == 0 and time.monotonic() - t0 > 0.5:
                inbox.put(("sample", time.time_ns(), KEYS.report(1), encode(restart), False))
                sent = 1
            elif sent == 1 and time.monotonic() - t0 > 3.5:
                inbox.put(("sample", time.time_ns(), KEYS.state(1), encode(extra), False))
                sent = 2
            time.sleep(0.01)

    t = threading.Thread(target=feed)
    t.start()
    try:
        opts = RecorderOptions(run=KEYS.run, connect=[], out=tmp_path / "r.mcap", quiet_s=5.0,
                               finish_timeout=20.0)
        drain = rloop._loop(rec, inbox, stop, {"count": 0}, opts)
        complete = rec.complete()
    finally:
        done.set()
        t.join()
    rec.finish()
    assert drain["drain"] == "complete, not quiet" and complete, (drain, rec.report()["totals"])


def test_an_early_deep_of_the_last_step_does_not_make_the_scenes_draw_before_their_states(
        tmp_path: Path) -> None:
    """Each step's Deep recorded before its States (two paths through the router). A step's
    scene waits for its States, or for the next step's Deep (the server has moved on). One
    Deep of step T - 1 first (anyone's, without access control) overtook every step: each
    scene was drawn at its Deep, showing the step before's states. Now only step T - 2's."""
    sc = _scenario(n=4, T=10)
    _, pairs = simulated_samples(sc, KEYS)
    deeps = {decode(p).step: (key, p) for key, p in pairs if key == KEYS.deep}
    early = []
    for key, p in pairs:  # a step's Deep before its States
        if key == KEYS.deep:
            continue
        if key == KEYS.state(0):
            early.append(deeps[decode(p).step])
        early.append((key, p))
    d = decode(deeps[sc.T - 1][1])
    rogue = (KEYS.deep, encode(Deep(d.sender, d.step, 10**6, 1, xbar=d.xbar, X=d.X, s=d.s, live=d.live)))

    def clouds(name: str, items: list) -> list[list]:
        _record(tmp_path / name, sc, _items(items))
        swarm = read_messages(tmp_path / name, topics=[SWARM_TOPIC])
        return [cloud_points(m.message)["xyz"].tolist() for m in swarm]

    genuine = clouds("genuine.mcap", early)
    assert len(genuine) == sc.T
    rogued = clouds("rogue.mcap", [rogue, *early])
    assert len(rogued) == sc.T and rogued[:-2] + rogued[-1:] == genuine[:-2] + genuine[-1:]
    # Two, of steps T - 2 and T - 1: the five steps before them alone (any two later Deeps
    # overtook a step in d5798ff: every step's scene again)
    d2 = decode(deeps[sc.T - 2][1])
    rogue2 = (KEYS.deep, encode(Deep(d2.sender, d2.step, 10**6 + 1, 1, xbar=d2.xbar, X=d2.X, s=d2.s,
                                     live=d2.live)))
    rogued = clouds("rogue2.mcap", [rogue, rogue2, *early])[1:]  # the rogue T - 2's, drawn at once
    assert rogued[:sc.T - 6] == genuine[:sc.T - 6] and rogued[-1] == genuine[-1]


@pytest.mark.parametrize("lost", [(3,), (3, 4), (3, 5)])
def test_lost_deeps_beside_a_straggler_hold_the_scenes_a_few_steps_not_to_the_end(lost) -> None:
    """Agent 0's State of step 2 and the Deeps of ``lost`` lost (each step's Deep before its
    States, as above): with only the next step's Deep overtaking a step, step 2 waited for a
    Deep that never came and every later scene was drawn only at the end (the live view froze);
    so it did with (3, 4) or (3, 5) lost while the next step's Deep or the two after it had to
    come. Two of the four after the next overtake it now."""
    from deepteams.broker.recording.channels import Derived

    sc = _scenario(n=4, T=12)
    _, pairs = simulated_samples(sc, KEYS)
    msgs = [decode(p) for _, p in pairs]
    derived = Derived(sc)
    live = 0
    for m in sorted((m for m in msgs if isinstance(m, State | Deep)),
                    key=lambda m: (m.step, isinstance(m, State))):
        if isinstance(m, State) and not (m.sender == 0 and m.step == 2):
            made = derived.on_state(m)
        elif isinstance(m, Deep) and m.step not in lost:
            made = derived.on_deep(m)
        else:
            continue
        live += sum(topic == SWARM_TOPIC for topic, _ in made)
    assert live == sc.T - len(lost), live  # every step's but the lost Deeps', as they went
    assert not [topic for topic, _ in derived.flush(final=True) if topic == SWARM_TOPIC]


def test_a_report_whose_counts_nest_too_deep_is_a_bad_report_not_an_exception(tmp_path: Path) -> None:
    """per_key = "[" * 10000 (within the wire's string limit) raised RecursionError out of
    json.loads, through the recorder's on_sample and analyze. A bad Report now, counted."""
    sc = _scenario()
    _, pairs = simulated_samples(sc, KEYS)
    deep = (KEYS.report(2), encode(Report(2, -1, 7, 7, per_key="[" * 10000)))
    rep = _record(tmp_path / "r.mcap", sc, _items([deep, *pairs]))
    assert rep["totals"]["bad_reports"] == 1 and rep["complete"], rep["totals"]
    from deepteams.broker.analysis import analyze

    assert analyze(tmp_path / "r.mcap")["published"][KEYS.state(2)] == sc.T
