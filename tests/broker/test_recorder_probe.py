"""A hostile probe of the recorder (its second): what one process can put on its own keys, or
one odd message, must not change what the recording says of the others or stop it drawing.

Real recorder (open_recording, every channel), genuine traffic from the in-process simulator,
fed as its loop does (loop.feed), the file read back. Each case was first shown to do harm on
the code before (as noted)."""

from __future__ import annotations

import json
from pathlib import Path

from broker_procs import cloud_points, simulated_samples

from deepteams.broker.recording import loop as rloop
from deepteams.broker.recording.layout import SWARM_TOPIC
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.reader import read_messages
from deepteams.common.model.scenario import load
from deepteams.common.wire import Deep, Event, Keys, Report, State, encode

KEYS = Keys("probe")


def _scenario(n: int = 4, T: int = 3):
    return load("example1-constrained", overrides={"team.n": n, "team.T": T})


def _record(path: Path, sc, items: list[tuple], tokens: tuple[str, ...] = ()) -> dict:
    opts = RecorderOptions(run=KEYS.run, connect=[], out=path, scenario_text=sc.source,
                           scenario_name=sc.name, overrides={"team.n": sc.n, "team.T": sc.T}, faults=False)
    rec = open_recording(opts)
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
