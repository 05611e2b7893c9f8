"""Analysis from the log alone equals the run's own summary, to the last bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from broker_procs import SCENARIO, SIZE, Procs, RecordedRun, run_cli, simulated_samples
from matplotlib import image
from matplotlib.figure import Figure

from deepteams.agents.plotting import plot_swarm
from deepteams.broker.analysis import ARRAYS, analyze, scalars, trajectory_from_log
from deepteams.broker.recording.layout import META_RUN
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.writer import LogWriter
from deepteams.broker.replay import iter_raw
from deepteams.common.control.gauge import deep
from deepteams.common.errors import LogError
from deepteams.common.model.cost import max_violation, team_cost
from deepteams.common.model.scenario import load
from deepteams.common.runtime.views import recording_report
from deepteams.common.wire import Keys

processes = pytest.mark.processes
PLOT_PIXELS = (624, 768)  # plot_swarm's figure: 6.4 x 5.2 in at 120 dpi (rows, columns)


@processes
def test_the_swarm_plot_draws_the_trajectory(recorded_run: RecordedRun, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Not only a PNG of some size: the figure is kept as it is saved (matplotlib's savefig
    still runs), and its axes must hold the paths, the center of mass and the target."""
    saved: list[Figure] = []
    real_savefig = Figure.savefig

    def keep(fig: Figure, *args, **kwargs):
        saved.append(fig)
        return real_savefig(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    traj = trajectory_from_log(recorded_run.mcap)
    n = recorded_run.scenario.n
    out = plot_swarm(traj, tmp_path / "swarm.png", shown=n)
    assert image.imread(out).shape[:2] == PLOT_PIXELS
    (fig,) = saved
    (ax,) = fig.axes
    lines = {line.get_label(): line for line in ax.get_lines()}
    com = lines["center of mass"]
    np.testing.assert_array_equal(np.column_stack(com.get_data()), traj.xbar)
    np.testing.assert_array_equal(np.column_stack(lines["target s"].get_data()), traj.s[-1:])
    # Every robot drawn (shown = n), each path exactly its trajectory, attacked ones dashed red.
    paths = [np.column_stack(line.get_data()) for line in ax.get_lines() if len(line.get_xdata()) > 1]
    for i in range(n):
        assert any(p.shape == traj.x[:, i].shape and np.array_equal(p, traj.x[:, i]) for p in paths), i
    for i in traj.attacked:
        red = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
        assert any(np.array_equal(np.column_stack(r.get_data()), traj.x[:, int(i)]) for r in red)
    # The data lies inside the axes' limits.
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 <= traj.x[..., 0].min() and traj.x[..., 0].max() <= x1
    assert y0 <= traj.x[..., 1].min() and traj.x[..., 1].max() <= y1


@processes
def test_analysis_equals_the_summary_of_deepteams_run(procs: Procs, tmp_path: Path) -> None:
    """``deepteams run`` records by default (the supervisor starts the recorder after the server
    listens and before any agent exists); the log alone gives back the summary exactly."""
    code, out, err = run_cli("run", SCENARIO, *SIZE, "--out", str(tmp_path), "--json", "--no-progress",
                             timeout=120)
    assert code == 0, err[-2000:]
    summary = json.loads(out)
    run = summary["run"]
    mcap = tmp_path / "run.mcap"
    assert summary["recording"]["complete"] and summary["recording"]["missing"] == 0
    assert summary["recording"]["written"] == summary["messages"]
    assert recording_report(tmp_path)["complete"]

    res = analyze(mcap)
    assert res["complete"] and res["run"] == run and (res["n"], res["T"]) == (summary["n"], summary["T"])
    assert res["cost"] == summary["cost"]
    assert res["max_violation"] == summary["max_violation"]
    with np.load(tmp_path / "trajectory.npz") as f:
        for name in ("x", "u", "xbar"):
            assert np.array_equal(res[name], f[name]), name
    assert res["deep_state_error"] == 0.0  # broadcast: agents use the exact deep state
    assert res["missing"] == 0 and res["malformed"] == 0


@processes
def test_analysis_of_a_standalone_recording(recorded_run: RecordedRun) -> None:
    res = analyze(recorded_run.mcap)
    sc = recorded_run.scenario
    assert res["cost"] == team_cost(sc, recorded_run.x, recorded_run.u)
    assert res["max_violation"] == max_violation(sc, recorded_run.x, recorded_run.u)
    assert np.array_equal(res["x"], recorded_run.x) and np.array_equal(res["u"], recorded_run.u)
    assert np.array_equal(res["xbar"], np.stack([deep(recorded_run.x[k], sc.alpha) for k in range(sc.T)]))
    assert np.array_equal(res["xbar_broadcast"], res["xbar"])
    keys = Keys(recorded_run.run)
    traffic = res["traffic"]
    report = recorded_run.report["channels"]
    assert {k: t["messages"] for k, t in traffic.items()} == {k: c["written"] for k, c in report.items()}
    assert {k: t["bytes"] for k, t in traffic.items()} == {k: c["bytes"] for k, c in report.items()}
    for i in range(sc.n):
        assert traffic[keys.state(i)]["messages_per_step"] == [1] * sc.T
        assert traffic[keys.register(i)]["outside_steps"]["messages"] >= 1
    assert traffic[keys.deep]["messages_per_step"] == [1] * sc.T
    assert sum(traffic[keys.deep]["bytes_per_step"]) == traffic[keys.deep]["bytes"]
    assert res["published"] == {k: c["published"] for k, c in report.items()}
    assert res["recorder_complete"] is True
    assert sorted(e["agent"] for e in res["events"] if e["kind"] == "joined") == list(range(sc.n))


@processes
def test_analyze_and_plot_commands(recorded_run: RecordedRun, procs: Procs, tmp_path: Path) -> None:
    code, out, err = run_cli("analyze", str(recorded_run.mcap), "--json", "--out", str(tmp_path / "t.npz"),
                             timeout=60)
    assert code == 0, err
    printed = json.loads(out)
    res = analyze(recorded_run.mcap)
    assert printed["cost"] == res["cost"] and not set(ARRAYS) & set(printed)
    assert printed == json.loads(json.dumps(scalars(res)))
    with np.load(tmp_path / "t.npz") as f:
        assert np.array_equal(f["x"], res["x"]) and np.array_equal(f["s"], recorded_run.scenario.s)
    code, out, err = run_cli("analyze", str(recorded_run.mcap), timeout=60)
    assert code == 0 and "cost " in out and "agent/*/state" in out, err
    traj = trajectory_from_log(recorded_run.mcap)
    assert traj.x.shape == (recorded_run.scenario.T, recorded_run.scenario.n, 2)
    assert traj.meta["cost"] == res["cost"]
    fig = tmp_path / "fig.png"
    code, _, err = run_cli("plot", str(recorded_run.mcap), "--out", str(fig), timeout=120)
    assert code == 0, err
    assert image.imread(fig).shape[:2] == PLOT_PIXELS
    code, _, err = run_cli("analyze", str(tmp_path / "missing.mcap"), timeout=60)
    assert code == 2 and "no such file" in err


def test_a_log_without_run_metadata_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with LogWriter(path) as log:
        log.add_metadata("something", {"a": "b"})
    with pytest.raises(LogError, match=META_RUN):
        analyze(path)


@pytest.mark.parametrize("with_scenario", [True, False])
def test_analysis_of_a_simulated_run(tmp_path: Path, with_scenario: bool) -> None:
    """Traffic of the in-process simulator through the recorder (no Zenoh): the same cost."""
    sc = load("example1-constrained-attacked", overrides={"team.n": 4, "team.T": 10})
    keys = Keys("sim")
    res, samples = simulated_samples(sc, keys)
    text = sc.source if with_scenario else ""
    rec = open_recording(RecorderOptions("sim", [], tmp_path / "sim.mcap", scenario_text=text,
                                         scenario_name=sc.name, overrides={"team.n": 4, "team.T": 10}))
    for t, (key, payload) in enumerate(samples):
        rec.on_sample(1 + t, key, payload)
    rec.finish()
    got = analyze(tmp_path / "sim.mcap")
    assert np.array_equal(got["x"], res.x) and np.array_equal(got["u"], res.u)
    assert got["complete"] and got["deep_state_error"] == 0.0
    if with_scenario:
        assert got["cost"] == team_cost(sc, res.x, res.u) == pytest.approx(res.cost, rel=1e-12)
        assert got["max_violation"] == max_violation(sc, res.x, res.u)
    else:  # shapes from the messages; the cost needs the scenario
        assert (got["n"], got["T"], got["cost"], got["scenario"]) == (4, 10, None, None)


@processes
def test_a_grouped_run_is_read_from_its_batches(grouped_run: tuple[Path, dict], tmp_path: Path) -> None:
    """A run whose agents are in groups (one Batch per group and step, real processes, real
    Zenoh, its own recorder): analyze, read_run, plot and the viewer's cloud see every agent's
    state of every step, as from States."""
    from broker_procs import cloud_points

    import deepteams
    from deepteams.broker.recording.layout import SWARM_TOPIC
    from deepteams.broker.recording.reader import read_messages

    d, summary = grouped_run
    keys = {s.key for s in iter_raw(d) if s.payload is not None}
    assert any("/group/" in k and k.endswith("/batch") for k in keys)
    assert not any(k.endswith("/state") for k in keys)  # every agent in a group
    res = analyze(d)
    assert res["complete"] and res["states_missing"] == 0 and res["malformed"] == 0
    assert res["consistency"]["violations"] == 0, res["consistency"]
    assert res["cost"] == summary["cost"] and res["missing"] == 0
    run = deepteams.read_run(d)
    assert np.array_equal(res["x"], run.x)
    rows = run.agent_states()
    assert rows["x"].shape == (10 * 8, 2)
    x = np.full_like(run.x, np.nan)
    x[rows["step"], rows["agent"]] = rows["x"]
    assert np.array_equal(x, run.x)
    clouds = [m.message for m in read_messages(d / "run.mcap", topics=[SWARM_TOPIC])]
    assert len(clouds) == 8
    assert np.array_equal(cloud_points(clouds[-1])["xyz"][:, :2], run.x[-1].astype(np.float32))
    fig = tmp_path / "fig.png"
    code, _, err = run_cli("plot", str(d / "run.mcap"), "--out", str(fig), timeout=120)
    assert code == 0, err[-2000:]
    assert fig.read_bytes()[1:4] == b"PNG"
