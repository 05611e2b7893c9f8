"""Recordings of many agents: raw channels only beyond MIRROR_AGENTS, and a file that runs out of
channel ids (MCAP's are 16-bit) records what it can and says what it could not, without dying.

A 10^4-agent run killed its recorder here: seven channels per agent passed 65535 and the
writer's struct.error ended the process. Real Recorder, real MCAP files, read back with the
mcap reader (replay's iter_raw).
"""

from __future__ import annotations

import json
from pathlib import Path

from broker_procs import simulated_samples

from deepteams.broker.recording import writer
from deepteams.broker.recording.layout import LOG_TOPIC, RAW_PREFIX
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.reader import read_messages
from deepteams.broker.recording.recorder import MIRROR_AGENTS
from deepteams.broker.replay import iter_raw
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys


def _record(tmp_path: Path, n: int, T: int) -> tuple[Path, dict, int]:
    overrides = {"team.n": n, "team.T": T}
    sc = load("example1-constrained", overrides=overrides)
    _, samples = simulated_samples(sc, Keys("big"))
    out = tmp_path / "run.mcap"
    rec = open_recording(RecorderOptions("big", [], out, scenario_text=sc.source, scenario_name=sc.name,
                                         overrides=overrides))
    for t, (key, payload) in enumerate(samples):
        rec.on_sample(rec.started_ns + 1 + t, key, payload)
    for i in range(n):
        rec.on_liveliness(rec.started_ns + 1, f"deepteams/big/alive/agent/{i}", True)
    return out, rec.finish(drain="test"), len(samples)


def _topics(path: Path) -> set[str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {c.topic for c in summary.channels.values()}


def test_beyond_mirror_agents_only_raw_channels(tmp_path: Path) -> None:
    out, report, sent = _record(tmp_path, MIRROR_AGENTS + 1, 2)
    assert report["complete"] and report["totals"]["missing"] == 0 and not report["mirrored"]
    topics = _topics(out)
    per_key = [t for t in topics if t.startswith("deepteams/")]
    assert per_key == []  # no JSON mirror, no liveliness channel per agent
    assert sum(t.startswith(RAW_PREFIX) for t in topics) == 3 * (MIRROR_AGENTS + 1) + 3
    assert sum(1 for s in iter_raw(out) if s.payload is not None) == sent  # replay reads them all
    assert report["totals"]["liveliness"] == MIRROR_AGENTS + 1


def test_at_mirror_agents_every_key_is_mirrored(tmp_path: Path) -> None:
    out, report, _ = _record(tmp_path, 3, 2)
    assert report["complete"] and report["mirrored"]
    topics = _topics(out)
    assert {"deepteams/big/agent/0/state", "deepteams/big/alive/agent/2"} <= topics


def test_a_file_out_of_channels_records_the_rest_and_says_so(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(writer, "MAX_CHANNELS", 100)  # 36 left for the keys of a 10-agent run
    out, report, sent = _record(tmp_path, 10, 3)
    t = report["totals"]
    assert t["over_channel_limit"] > 0 and not report["complete"]
    assert t["missing"] == t["over_channel_limit"]  # each one missing, none counted as written
    topics = _topics(out)
    of_keys = sum(t.startswith(("deepteams/", RAW_PREFIX)) for t in topics)
    assert len(topics) <= 100 and 100 - 64 - 10 <= of_keys <= 100 - 64  # the derived ones kept theirs
    written = sum(1 for s in iter_raw(out) if s.payload is not None)
    assert 0 < written == t["written"] < sent
    lines = [m.message["message"] for m in read_messages(out, topics=[LOG_TOPIC])]
    (said,) = [s for s in lines if s.startswith("not recorded:")]
    assert "16-bit" in said


def test_a_later_report_replaces_its_senders_counts(tmp_path: Path) -> None:
    """The published counts are kept up to date Report by Report (10^4 closing Reports were
    quadratic): a sender's second Report replaces its first; the sums equal a recount."""
    from deepteams.common.wire import Report, encode

    sc = load("example1-constrained", overrides={"team.n": 3, "team.T": 2})
    rec = open_recording(RecorderOptions("big", [], tmp_path / "again.mcap", scenario_text=sc.source,
                                         scenario_name=sc.name, overrides={"team.n": 3, "team.T": 2}))
    keys = Keys("big")
    sent = [(0, {keys.state(0): 2, keys.register(0): 1}), (1, {keys.state(1): 2, keys.register(1): 0}),
            (0, {keys.state(0): 5}), (1, {keys.state(1): 2, keys.register(1): 0})]
    for t, (sender, per_key) in enumerate(sent):
        rec.on_sample(rec.started_ns + 1 + t, keys.report(sender),
                      encode(Report(sender, -1, t + 1, 1 + t, per_key=json.dumps(per_key))))
    want: dict[str, int] = {}
    for per_key in (sent[2][1], sent[3][1]):  # the last Report of each sender
        for k, v in per_key.items():
            want[k] = want.get(k, 0) + v
    assert rec.published == want and keys.register(0) not in rec.published
    assert rec.published[keys.register(1)] == 0  # counted by a Report, as zero
    rec.finish(drain="test")
