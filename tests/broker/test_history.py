"""The history checker of ``deepteams analyze``: 0 on a genuine run, and it sees every tampering."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest
from broker_procs import simulated_samples

from deepteams.broker.analysis import analyze
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys

N, T = 5, 12
SC = load("example1-attacked", overrides={"team.n": N, "team.T": T})
KEYS = Keys("sim")


def _record(tmp_path: Path, samples: list[tuple[str, bytes]]) -> dict:
    path = tmp_path / "sim.mcap"
    rec = open_recording(RecorderOptions("sim", [], path, scenario_text=SC.source, scenario_name=SC.name,
                                         overrides={"team.n": N, "team.T": T}))
    for t, (key, payload) in enumerate(samples):
        rec.on_sample(1_000 + t, key, payload)
    rec.finish(drain="test")
    return analyze(tmp_path)  # the run directory: every segment in it


def _edit(payload: bytes, field: int, value) -> bytes:
    raw = msgpack.unpackb(payload)
    raw[6 + field] = value
    return msgpack.packb(raw)


def _find(samples, key: str, step: int) -> int:
    return next(j for j, (k, p) in enumerate(samples) if k == key and msgpack.unpackb(p)[3] == step)


def test_a_genuine_run_is_consistent(tmp_path: Path) -> None:
    _, samples = simulated_samples(SC, KEYS)
    res = _record(tmp_path, samples)
    assert res["complete"] and res["consistency"]["violations"] == 0, res["consistency"]


@pytest.mark.parametrize("tamper", ["state", "deep", "drop", "duplicate", "contribution"])
def test_every_tampering_is_a_violation_of_its_kind(tamper: str, tmp_path: Path) -> None:
    _, samples = simulated_samples(SC, KEYS)
    j = _find(samples, KEYS.state(2), 6)
    key, payload = samples[j]
    x = msgpack.unpackb(payload)[6]
    if tamper == "state":  # a state off its plant (its contribution and the aggregate follow it)
        moved = [x[0] + 1e-3, x[1]]
        samples[j] = (key, _edit(_edit(payload, 0, moved), 1, [SC.alpha[2] * v for v in moved]))
        want = {"plant"}
    elif tamper == "deep":
        d = _find(samples, KEYS.deep, 6)
        samples[d] = (KEYS.deep, _edit(samples[d][1], 1, [0.5, 0.5]))
        want = {"aggregate"}
    elif tamper == "drop":
        del samples[j]
        want = {"missing"}
    elif tamper == "duplicate":
        samples.insert(j + 1, (key, _edit(payload, 0, [x[0], x[1] + 1.0])))
        want = {"duplicate"}
    else:
        samples[j] = (key, _edit(payload, 1, [x[0], x[1]]))  # alpha_2 x_2 replaced by x_2
        want = {"contribution", "aggregate"}
    got = _record(tmp_path, samples)["consistency"]
    assert got["violations"] > 0
    assert {k for k, v in got["by_kind"].items() if v} >= want, got


def test_a_run_directory_is_read_as_its_segments_in_order(tmp_path: Path) -> None:
    """After a recorder restart a run spans run.mcap, run.1.mcap, ...: analysis and replay read
    them all, in the order they were written (run.10.mcap after run.2.mcap)."""
    from deepteams.broker.replay import iter_raw, segments

    _, samples = simulated_samples(SC, KEYS)
    cut = len(samples) // 3
    parts = [samples[:cut], samples[cut:2 * cut], samples[2 * cut:]]
    names = ["run.mcap", "run.2.mcap", "run.10.mcap"]
    for name, part in zip(names, parts, strict=True):
        rec = open_recording(RecorderOptions("sim", [], tmp_path / name, scenario_text=SC.source,
                                             scenario_name=SC.name, overrides={"team.n": N, "team.T": T}))
        for t, (key, payload) in enumerate(part):
            rec.on_sample(1_000 + t, key, payload)
        rec.finish(drain="test")
    assert [p.name for p in segments(tmp_path)] == names
    assert [s.payload for s in iter_raw(tmp_path) if s.payload is not None] == [p for _, p in samples]
    res = analyze(tmp_path)
    assert res["complete"] and res["missing"] == 0 and res["consistency"]["violations"] == 0
