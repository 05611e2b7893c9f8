"""``deepteams study``: the CSV contract, the baselines, and the real-process agreement check."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deepteams.agents.study import COLUMNS

pytestmark = pytest.mark.processes


def test_study_writes_the_table_and_plots(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "deepteams.agents.cli", "study", "example1-constrained", "--n", "6",
         "--steps", "12", "--topologies", "ring", "complete", "--rounds", "1", "3", "--accel",
         "none", "chebyshev", "--no-progress", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    with open(tmp_path / "study.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == COLUMNS
    topologies = {r["topology"] for r in rows}
    assert {"broadcast", "predicted", "ring", "complete"} <= topologies
    assert float(next(r for r in rows if r["topology"] == "broadcast")["gap_pct"]) == 0.0
    zenoh = [r for r in rows if r["source"] == "zenoh"]
    # Real processes check every K of the grid (on the first topology) and every topology.
    assert sorted((r["topology"], int(r["rounds"])) for r in zenoh) == [
        ("complete", 3), ("ring", 1), ("ring", 3)]
    for r in zenoh:
        assert float(r["zenoh_cost_diff"]) < 1e-9  # the twin is the protocol
        # Where its time went: the run's summary measured its launch and its steps (an empty
        # cell when it did not), the study its wall time and the CPU of its processes.
        timing = ("zenoh_launch_s", "zenoh_stepping_s", "zenoh_wall_s", "zenoh_cpu_s")
        assert all(r[c] != "" and np.isfinite(float(r[c])) for c in timing), r
    ring = sorted((r for r in rows if r["topology"] == "ring" and r["source"] == "in-process"
                   and r["accel"] == "none"), key=lambda r: int(r["rounds"]))
    assert float(ring[-1]["deep_error"]) < float(ring[0]["deep_error"])  # more rounds, less error
    png = tmp_path / "tradeoff.png"
    from matplotlib import image

    img = image.imread(png)[..., :3]
    assert img.shape[:2] == (528, 1320)  # two panels, 12 x 4.8 in at 110 dpi
    for half in (img[:, :660], img[:, 660:]):  # each panel holds curves, not only axes
        colored = (half.max(axis=2) - half.min(axis=2)) > 0.3
        assert colored.sum() > 500


def test_the_grid_is_the_same_in_one_or_many_workers(tmp_path: Path) -> None:
    from deepteams.agents.study import StudyOptions, run_study
    from deepteams.common.model.scenario import load

    sc = load("example1-constrained", overrides={"team.n": 12, "team.T": 8})
    timing = {"wall_per_step_s"}

    def grid(workers: int) -> list[dict]:
        rows = run_study(StudyOptions(
            scenario=sc, scenario_arg="example1-constrained", out=tmp_path / str(workers),
            topologies=("ring", "star"), rounds=(1, 4), zenoh=False, progress=False,
            workers=workers))
        return [{k: v for k, v in r.items() if k not in timing} for r in rows]

    assert grid(1) == grid(2)


def test_a_configuration_that_cannot_run_is_a_row_with_its_reason_and_the_study_goes_on(tmp_path) -> None:
    """Before: at n = 20 the default geometric graph is disconnected, and the study died after
    50 of its 62 rows with "graph is disconnected: 3 components", leaving its folder empty."""
    out = tmp_path / "s"
    p = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "study", "example1-constrained",
                        "--n", "20", "--steps", "10", "--rounds", "1", "5", "--no-zenoh", "--no-progress",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = list(csv.DictReader((out / "study.csv").read_text().splitlines()))
    failed = [r for r in rows if r["error"]]
    assert {r["topology"] for r in failed} == {"geometric"} and len(failed) == 4  # K = 1, 5; two accels
    assert all("disconnected" in r["error"] and r["cost"] == "" for r in failed)
    others = [r for r in rows if not r["error"]]
    assert len(others) == len(rows) - 4 and all(np.isfinite(float(r["cost"])) for r in others)
    assert "4 could not run" in p.stdout and (out / "tradeoff.png").exists()


def test_a_study_cut_short_keeps_the_rows_it_had_measured(tmp_path) -> None:
    import os
    import signal
    import time

    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", "deepteams.agents.cli", "study", "example1-constrained",
                             "--n", "60", "--steps", "60", "--no-zenoh", "--no-progress",
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:  # bounded: a few grid rows
            if (out / "study.csv").exists() and len((out / "study.csv").read_text().splitlines()) >= 6:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the study ended before it could be cut short"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    rows = list(csv.DictReader((out / "study.csv").read_text().splitlines()))
    assert len(rows) >= 5 and all(set(r) == set(COLUMNS) for r in rows)
    assert all(r["error"] or np.isfinite(float(r["cost"])) for r in rows)
