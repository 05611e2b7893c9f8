"""The history checker of ``deepteams analyze``: 0 on a genuine run, and it sees every tampering."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest
from broker_procs import simulated_samples

from deepteams.broker.analysis import analyze
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.replay import iter_raw
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys, State, encode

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


GROUPS = ((0, 1), (3, 4))  # agents 0-1 and 3-4 in groups, agent 2 alone


def _edit_batch(payload: bytes, **change) -> bytes:
    """A Batch payload with fields replaced (packed rows as float64 bytes)."""
    raw = msgpack.unpackb(payload)
    names = ["count", "x", "u_prev", "partial", "slack", "solve_ns"]
    for name, value in change.items():
        raw[6 + names.index(name)] = value
    return msgpack.packb(raw)


def test_a_grouped_run_is_read_as_its_agents_states(tmp_path: Path) -> None:
    """Batches and States mixed: every agent's state of every step, the cost, 0 violations."""
    res_sim, samples = simulated_samples(SC, KEYS, GROUPS)
    assert any(k.endswith("/batch") for k, _ in samples) and any(k.endswith("/state") for k, _ in samples)
    res = _record(tmp_path, samples)
    assert res["complete"] and res["states_missing"] == 0 and res["malformed"] == 0, res["consistency"]
    assert res["consistency"]["violations"] == 0, res["consistency"]
    assert np.array_equal(res["x"], res_sim.x) and res["missing"] == 0


@pytest.mark.parametrize("tamper", ["partial", "row", "drop", "duplicate", "state"])
def test_every_tampering_of_a_batch_is_a_violation_of_its_kind(tamper: str, tmp_path: Path) -> None:
    _, samples = simulated_samples(SC, KEYS, GROUPS)
    j = _find(samples, KEYS.batch(3, 4), 6)
    key, payload = samples[j]
    x = np.frombuffer(msgpack.unpackb(payload)[7], dtype="<f8").reshape(2, 2).copy()
    missing = 0
    if tamper == "partial":  # a partial unlike its rows: refused by the check, and the aggregate
        samples[j] = (key, _edit_batch(payload, partial=[0.5, 0.5]))
        want = {"contribution", "aggregate"}
    elif tamper == "row":  # agent 4 off its plant, its partial made to follow (so it "fits")
        x[1, 0] += 1e-3
        part = (SC.alpha[3:5, None] * x).sum(axis=0).tolist()
        samples[j] = (key, _edit_batch(payload, x=x.tobytes(), partial=part))
        want = {"plant", "aggregate"}
    elif tamper == "drop":
        del samples[j]
        want, missing = {"missing"}, 2
    elif tamper == "duplicate":
        x[0, 1] += 1.0
        samples.insert(j + 1, (key, _edit_batch(payload, x=x.tobytes())))
        want = {"duplicate"}
    else:  # a State for agent 3, which its group already sent, with another x
        samples.insert(j + 1, (KEYS.state(3), encode(State(3, 6, 99, 1, x=(x[0, 0] + 1.0, x[0, 1]),
                                                           contrib=(0.0, 0.0), u_prev=(0.0, 0.0)))))
        want = {"duplicate"}
    res = _record(tmp_path, samples)
    got = res["consistency"]
    assert got["violations"] > 0
    assert {k for k, v in got["by_kind"].items() if v} >= want, got
    if tamper == "drop":  # the missing agents by name; both of the group
        assert res["states_missing"] == missing and res["states_missing_by_agent"] == {3: 1, 4: 1}
        assert got["by_kind"]["missing"] == missing


def test_a_batch_that_does_not_fit_its_group_is_malformed_and_kept(tmp_path: Path) -> None:
    """Wrong count, rows of the wrong length, another group's key: each counted malformed by
    the recorder and by analyze, its bytes kept on the raw channel, the rest of the run read."""
    _, samples = simulated_samples(SC, KEYS, GROUPS)
    j = _find(samples, KEYS.batch(3, 4), 6)
    key, payload = samples[j]
    raw = msgpack.unpackb(payload)
    bad = [(key, _edit_batch(payload, count=3)),
           (key, _edit_batch(payload, x=raw[7][:24])),
           (key, _edit_batch(payload, partial=[1.0, 2.0, 3.0])),
           (KEYS.batch(0, 1), payload),  # group 3-4's batch on group 0-1's key
           (KEYS.batch(3, 5), payload)]  # a group of three that sends two rows
    path = tmp_path / "sim.mcap"
    rec = open_recording(RecorderOptions("sim", [], path, scenario_text=SC.source, scenario_name=SC.name,
                                         overrides={"team.n": N, "team.T": T}))
    for t, (k, p) in enumerate(samples[:j] + bad + samples[j:]):
        rec.on_sample(1_000 + t, k, p)
    report = rec.finish(drain="test")
    totals = report["totals"]
    assert totals["malformed"] == len(bad) and totals["written"] == len(samples) + len(bad)
    kept = [s.payload for s in iter_raw(path) if s.payload is not None]
    assert all(p in kept for _, p in bad) and len(kept) == len(samples) + len(bad)
    res = analyze(path)
    assert res["malformed"] == len(bad) and res["complete"] and res["consistency"]["violations"] == 0
