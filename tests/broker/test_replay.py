"""Replay: a recording of a replay carries exactly the original payloads, with scaled timing."""

from __future__ import annotations

import json
import signal
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest
from broker_procs import LOGCLI, Procs, RecordedRun

from deepteams.broker.recording.layout import wire_json
from deepteams.broker.recording.reader import read_messages
from deepteams.broker.recording.writer import LogWriter
from deepteams.broker.replay import iter_raw, replay
from deepteams.common.errors import ConfigError, LogError
from deepteams.common.runtime.bus import free_endpoint
from deepteams.common.wire import decode

processes = pytest.mark.processes


def payloads(path: Path, pattern: str | None = None) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    for s in iter_raw(path, pattern=pattern):
        if s.payload is not None:
            out[s.key].append(s.payload)
    return dict(out)


@processes
def test_iter_raw_gives_the_payloads_behind_the_json(recorded_run: RecordedRun) -> None:
    typed = {(m.topic, m.sequence, m.log_time_ns): m.message for m in read_messages(recorded_run.mcap)
             if m.schema_name.startswith("deepteams.wire.")}
    samples = [s for s in iter_raw(recorded_run.mcap) if s.payload is not None]
    assert len(samples) == len(typed) == recorded_run.report["totals"]["written"]
    assert [s.log_time_ns for s in samples] == sorted(s.log_time_ns for s in samples)
    for s in samples:
        msg = decode(s.payload)
        assert typed[(s.key, msg.seq, s.log_time_ns)] == wire_json(msg)
    alive = [s for s in iter_raw(recorded_run.mcap) if s.payload is None]
    assert sum(s.alive for s in alive) == sum(not s.alive for s in alive) == recorded_run.scenario.n


def test_replay_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="speed"):
        replay(tmp_path / "none.mcap", speed=-1.0)
    with pytest.raises(ConfigError, match="speed"):
        replay(tmp_path / "none.mcap", speed=float("nan"))
    with pytest.raises(ConfigError, match="no such recording"):
        replay(tmp_path / "none.mcap")
    empty = tmp_path / "empty.mcap"
    with LogWriter(empty) as log:
        log.channel("/x", "t", {"type": "object"})
        log.write("/x", {}, log_time_ns=1)
    with pytest.raises(LogError, match="no recorded payloads"):
        replay(empty, connect=["tcp/127.0.0.1:1"])


@processes
def test_a_recording_of_a_replay_has_the_original_payloads(recorded_run: RecordedRun, procs: Procs,
                                                           tmp_path: Path) -> None:
    endpoint = free_endpoint()
    copy, report = tmp_path / "replayed.mcap", tmp_path / "replayed.json"
    procs.router(endpoint)  # a fresh router: nothing else on it
    rec = procs.recorder(endpoint, recorded_run.run, copy, "--report", str(report))
    speed = 4.0
    launched_ns = time.time_ns()
    code, out, err = procs.start([*LOGCLI, "replay", str(recorded_run.mcap), "--connect", endpoint,
                                  "--speed", str(speed)]).wait(60)
    assert code == 0, err
    written = recorded_run.report["totals"]["written"]
    assert f"replayed {written} messages" in out
    code, _, err = rec.stop(signal.SIGINT)
    assert code == 0, err
    assert payloads(copy) == payloads(recorded_run.mcap)
    # The replayed Reports vouch for the copy as they did for the original.
    rep = json.loads(report.read_text())
    assert rep["complete"] and rep["totals"]["written"] == rep["totals"]["published"] == written
    # Pacing: a message logged dt after the first is published dt / speed after the replay
    # starts, never earlier; the replay starts after it was launched, and the copy stamps
    # arrival (later still). So each copy time is at least launch + dt / speed, whatever the
    # load (which only delays). How close to that it comes: benchmarks/bench_replay_pacing.py.
    first = min(s.log_time_ns for s in iter_raw(recorded_run.mcap) if s.payload is not None)
    due = {(s.key, s.payload): launched_ns + (s.log_time_ns - first) / speed
           for s in iter_raw(recorded_run.mcap) if s.payload is not None}
    arrived = [(s.key, s.payload, s.log_time_ns) for s in iter_raw(copy) if s.payload is not None]
    assert len(arrived) == len(due)
    early = [(key, t - due[(key, payload)]) for key, payload, t in arrived if t < due[(key, payload)]]
    assert early == []


@processes
def test_replay_of_some_topics_as_fast_as_possible(recorded_run: RecordedRun, procs: Procs,
                                                  tmp_path: Path) -> None:
    endpoint = free_endpoint()
    copy, report = tmp_path / "cloud.mcap", tmp_path / "cloud.json"
    procs.router(endpoint)
    # The cloud's Report also counts keys that are not replayed here: do not wait for them.
    rec = procs.recorder(endpoint, recorded_run.run, copy, "--finish-timeout", "0.5", "--report",
                         str(report))
    pattern = f"deepteams/{recorded_run.run}/cloud/*"
    result: dict = {}

    def run_replay() -> None:
        result["counts"] = replay(recorded_run.mcap, speed=0, topics=pattern, connect=[endpoint],
                                  stop=stop)

    stop = threading.Event()
    worker = threading.Thread(target=run_replay, daemon=True)
    worker.start()
    worker.join(60)
    if worker.is_alive():
        stop.set()
        worker.join(10)
        raise AssertionError("replay(speed=0) did not return within 60 s")
    code, _, err = rec.stop(signal.SIGINT)
    assert code == 0, err
    cloud = payloads(recorded_run.mcap, pattern)
    counts = result["counts"]
    assert counts == {k: len(v) for k, v in cloud.items()}
    assert set(counts) == {f"deepteams/{recorded_run.run}/cloud/{c}" for c in ("params", "deep", "report")}
    assert payloads(copy) == cloud
    # Only the cloud's keys came, so its Report (which counts the stop too) is never satisfied:
    # the drain ends at the finish timeout (the reason the recorder gives; a second signal or
    # a complete recording would give another).
    rep = json.loads(report.read_text())
    assert rep["drain"] == "timeout" and not rep["complete"], rep


@processes
def test_a_replay_of_a_grouped_run_has_its_batches(grouped_run, procs: Procs, tmp_path: Path) -> None:
    """Batches replay as any payload: a fresh recorder of the replay holds the same bytes,
    complete against the replayed Reports, and reads as the same run."""
    from deepteams.broker.analysis import analyze

    d, summary = grouped_run
    endpoint = free_endpoint()
    copy, report = tmp_path / "replayed.mcap", tmp_path / "replayed.json"
    procs.router(endpoint)
    run = json.loads((d / "summary.json").read_text())["run"]
    rec = procs.recorder(endpoint, run, copy, "--report", str(report), "--scenario", "example1-attacked",
                         "--n", "10", "--steps", "8")
    code, out, err = procs.start([*LOGCLI, "replay", str(d / "run.mcap"), "--connect", endpoint,
                                  "--speed", "50"]).wait(60)
    assert code == 0, err
    code, _, err = rec.stop(signal.SIGINT)
    assert code == 0, err
    original = payloads(d / "run.mcap")
    assert payloads(copy) == original and any(k.endswith("/batch") for k in original)
    assert json.loads(report.read_text())["complete"]
    res = analyze(copy)
    assert res["complete"] and res["consistency"]["violations"] == 0 and res["cost"] == summary["cost"]
