"""The recorder's hot path: what its loop hands over in bursts (``loop.feed``: runs of States on
``Recorder._states``) is recorded exactly as :meth:`Recorder.on_sample` records each sample
alone, hostile samples among them."""

from __future__ import annotations

from pathlib import Path

from broker_procs import simulated_samples

from deepteams.broker.recording import loop as rloop
from deepteams.broker.recording.layout import TRAILS_TOPIC
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.reader import read_messages
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys, State, encode


def _recorder(sc, path: Path):
    return open_recording(RecorderOptions("sim", [], path, scenario_text=sc.source, scenario_name=sc.name,
                                          overrides={"team.n": sc.n, "team.T": sc.T}, faults=False))


def _messages(path: Path) -> list[tuple]:
    """Every message but the trails (drawn at most every TRAIL_PERIOD_S of wall time); those
    stamped with the wall clock (the world frame at the start, the recorder's closing lines: the
    stream's own times are below 10^15 ns) without their times."""
    out = []
    for m in read_messages(path):
        if m.topic == TRAILS_TOPIC:
            continue
        if m.log_time_ns < 10**15:
            out.append((m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, repr(m.message)))
        else:
            timeless = {k: v for k, v in m.message.items() if k != "timestamp"}
            out.append((m.topic, 0, 0, m.sequence, repr(timeless)))
    return sorted(out)


def _hostile_stream(sc, keys: Keys) -> list[tuple]:
    """The run's samples as inbox items, with, in the middle of the States of step 5: a copy of
    an earlier State from a caching publisher (its cache sending it again), agent 3's key carrying
    agent 4's State, a State cut short, a non-finite one, and another with the identity of an
    earlier one and other bytes (a conflict)."""
    _, samples = simulated_samples(sc, keys)
    items = [("sample", 1_000 + t, key, payload, False) for t, (key, payload) in enumerate(samples)]
    states = [j for j, it in enumerate(items) if it[2] == keys.state(2)]
    at = states[5]
    earlier = items[states[2]] = items[states[2]][:4] + (True,)  # from a caching publisher
    forged = encode(State(4, 5, 99, 7, x=(0.0, 0.0), contrib=(0.0, 0.0), u_prev=(0.0, 0.0)))
    nan = encode(State(3, 5, 98, 8, x=(float("nan"), 0.0), contrib=(0.0, 0.0), u_prev=(0.0, 0.0)))
    genuine = items[states[3]][3]
    same_id_other_bytes = bytearray(earlier[3])
    same_id_other_bytes[-2] ^= 1
    hostile = [("sample", 5_000, earlier[2], earlier[3], True),
               ("sample", 5_001, keys.state(3), forged, False),
               ("sample", 5_002, keys.state(3), genuine[:-3], False),
               ("sample", 5_003, keys.state(3), nan, False),
               ("sample", 5_004, keys.state(2), bytes(same_id_other_bytes), False)]
    return items[:at] + hostile + items[at:]


def test_bursts_record_what_one_sample_at_a_time_records(tmp_path: Path) -> None:
    sc = load("example1-constrained", overrides={"team.n": 6, "team.T": 12})
    keys = Keys("sim")
    items = _hostile_stream(sc, keys)
    one = _recorder(sc, tmp_path / "one.mcap")
    for _, t, key, payload, cached in items:
        one.on_sample(t, key, payload, cached)
    burst = _recorder(sc, tmp_path / "burst.mcap")
    rloop.feed(burst, items)
    assert len(burst._pairs) == sc.n  # every agent's States after its first went the run way
    a, b = one.finish(drain="test"), burst.finish(drain="test")
    for r in (a, b):
        r.pop("wall_s", None)
    assert a["totals"] == b["totals"] and a["channels"] == b["channels"]
    assert a["totals"]["malformed"] == 3 and a["totals"]["duplicates"] == 1 \
        and a["totals"]["conflicts"] == 1  # the hostile ones, counted
    assert _messages(tmp_path / "one.mcap") == _messages(tmp_path / "burst.mcap")
