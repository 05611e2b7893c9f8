"""What a recording holds, counted from the file (``deepteams analyze``, and foxglove's own MCAP
reader) rather than from the recorder's bookkeeping, which a recorder that loses samples but
counts them anyway would keep right; and the log times, which must be wall-clock nanoseconds.

* Over 10^4 messages, in process (no Zenoh, a few seconds): the traffic of a simulated broadcast
  run fed to the recorder, then read back: every message is in the file once, in order, and
  ``deepteams analyze`` counts each key's messages equal to its sender's Report.
* A real run (``deepteams run``, processes over Zenoh): ``deepteams analyze`` on its directory
  counts what the senders themselves counted (the summary's ``messages``, from each process's
  own counters), and every log time lies between the wall-clock instants before the launch
  and after the run, at or after the sender's own stamp.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from broker_procs import run_cli, simulated_samples
from mcap.reader import make_reader
from tests_agents_procs import run_json

from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys, decode

CLI = [sys.executable, "-m", "deepteams.agents.cli"]
RAW = "raw/"  # the recorder's exact-payload topics: raw/<key>


def _analyze(path: Path) -> dict:
    """``deepteams analyze --json``: the counts from the file alone, in another process."""
    code, out, err = run_cli("analyze", str(path), "--json", timeout=300)
    assert code == 0, err[-2000:]
    return json.loads(out)


def _raw_messages(path: Path) -> list[tuple[str, bytes, int, int]]:
    """(key, payload, log_time, publish_time) of every raw/<key> message, with foxglove's reader."""
    import base64

    out = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic.startswith(RAW):
                data = json.loads(message.data)
                out.append((channel.topic[len(RAW):], base64.b64decode(data["data"]),
                            message.log_time, message.publish_time))
    return out


def _check_counts(res: dict, sent: Counter) -> None:
    """analyze's counts (from the file) against what was sent, key by key."""
    assert res["malformed"] == 0 and res["duplicates"] == 0
    assert res["missing"] == 0 and res["complete"], {k: res[k] for k in ("missing", "complete")}
    assert {k: t["messages"] for k, t in res["traffic"].items()} == dict(sent)
    assert res["messages"] == sum(sent.values())
    # Every sender's Report (its own count per key) agrees with the file, key by key.
    assert res["published"] == {k: v for k, v in sent.items() if k in res["published"]}
    assert sum(res["published"].values()) == res["messages"]


def test_a_recording_of_more_than_ten_thousand_messages_holds_each_once(tmp_path: Path) -> None:
    sc = load("example1", overrides={"team.n": 100, "team.T": 100})
    keys = Keys("tenk")
    _, samples = simulated_samples(sc, keys)
    assert len(samples) > 10_000
    path = tmp_path / "run.mcap"
    rec = open_recording(RecorderOptions("tenk", [], path, scenario_text=sc.source,
                                         scenario_name=sc.name,
                                         overrides={"team.n": 100, "team.T": 100}))
    t0 = 1_800_000_000_000_000_000
    for j, (key, payload) in enumerate(samples):
        rec.on_sample(t0 + j, key, payload)
    report = rec.finish()
    raw = _raw_messages(path)
    # The file, read by another implementation: every payload once, in the order received,
    # with the log time it was received at.
    assert [(k, p) for k, p, _, _ in raw] == samples
    assert [lt for _, _, lt, _ in raw] == [t0 + j for j in range(len(samples))]
    sent = Counter(k for k, _ in samples)
    res = _analyze(path)
    _check_counts(res, sent)
    assert report["complete"] and report["totals"]["written"] == res["messages"]


@pytest.mark.processes
def test_a_real_run_is_counted_from_its_file_and_logged_in_wall_clock_nanoseconds(tmp_path: Path) -> None:
    before = time.time_ns()
    summary = run_json("run", "example1-constrained", "--n", "4", "--steps", "20", "--out",
                       str(tmp_path))
    after = time.time_ns()
    assert summary["status"] == "finished", summary.get("error")
    res = _analyze(tmp_path)
    # The senders' own counters (the summary adds up each process's) against the file.
    assert res["messages"] == summary["messages"] == summary["recording"]["written"]
    raw = _raw_messages(tmp_path / "run.mcap")
    sent = Counter(k for k, _, _, _ in raw)
    _check_counts(res, sent)
    assert res["published"] and set(res["published"]) == set(sent)  # every key is reported
    # Log times: wall-clock ns of this run (not us, ms or a monotonic clock), never before
    # the sender stamped the message (one host, one clock).
    for key, payload, log_time, publish_time in raw:
        msg = decode(payload)
        assert before <= log_time <= after, (key, before, log_time, after)
        assert publish_time == msg.stamp_ns and msg.stamp_ns <= log_time, (key, msg.stamp_ns, log_time)
