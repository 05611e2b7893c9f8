"""The derived cost plot of a scenario whose factors change (a time-varying attack) is the team
cost of the standard form, step by step, and every step keeps its scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from broker_procs import simulated_samples

from deepteams.broker.recording import loop as rloop
from deepteams.broker.recording.layout import LOG_TOPIC, PLOT_COST_TOPIC, SCENE_TOPIC, SWARM_TOPIC
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.reader import read_messages
from deepteams.common.model.cost import step_costs, team_cost
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys


def test_the_cost_plot_of_a_time_varying_attack_is_the_team_cost_step_by_step(tmp_path: Path) -> None:
    """The factors (alpha, gamma, Qbar) change at steps 29 and 60; each step is charged with
    its own phase's (before, every step after the first change raised in the cost plot, and
    the exception also took the step's scene with it)."""
    sc = load("attack-timevarying", overrides={"team.n": 8})
    assert len(sc.phase_starts) == 3
    keys = Keys("sim")
    res, samples = simulated_samples(sc, keys)
    rec = open_recording(RecorderOptions("sim", [], tmp_path / "tv.mcap", scenario_text=sc.source,
                                         scenario_name=sc.name, overrides={"team.n": sc.n}, faults=False))
    rloop.feed(rec, [("sample", 1_000 + t, key, payload, False) for t, (key, payload) in enumerate(samples)])
    rec.finish(drain="test")
    path = tmp_path / "tv.mcap"
    costs = [m.message for m in read_messages(path, topics=[PLOT_COST_TOPIC])]
    assert [c["step"] for c in costs] == list(range(sc.T))
    np.testing.assert_allclose([c["stage_cost"] for c in costs], step_costs(sc, res.x, res.u), rtol=1e-12)
    assert costs[-1]["team_cost_so_far"] == pytest.approx(team_cost(sc, res.x, res.u), rel=1e-12)
    assert len(list(read_messages(path, topics=[SCENE_TOPIC]))) == sc.T
    assert len(list(read_messages(path, topics=[SWARM_TOPIC]))) == sc.T
    warnings = [m.message["message"] for m in read_messages(path, topics=[LOG_TOPIC])
                if "no derived output" in m.message["message"]]
    assert warnings == []
