"""The Python API (``import deepteams``): the contract scripts and notebooks use, over real
processes; the version in ``summary.json``, the MCAP metadata and ``deepteams --version``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import deepteams
import deepteams.version
from deepteams.common.errors import ConfigError

# The issue's script, as a user writes it: every name it uses is the API's.
SCRIPT = r"""
import json, sys
import deepteams

sc = deepteams.load("example1-constrained", n=10, steps=20)
ref = deepteams.solve(sc)
s = deepteams.run(sc, out=sys.argv[1])
r = deepteams.read_run(s.run_dir)
topics, times = set(), []
for m in r.messages():
    topics.add(m.topic)
    times.append(m.log_time_ns)
print(json.dumps({
    "interactive": sys.stdin.isatty() or sys.stdout.isatty(),
    "status": s.status, "cost": s.cost, "ref_cost": ref.cost, "run_dir": str(s.run_dir),
    "x_diff": float(abs(r.x - ref.x).max()), "u_diff": float(abs(r.u - ref.u).max()),
    "xbar_diff": float(abs(r.xbar - ref.xbar).max()), "shape": list(r.x.shape),
    "messages": len(times), "topics": sorted(topics), "ordered": times == sorted(times),
    "summary_version": r.summary["version"], "version": deepteams.__version__,
    "metadata": r.metadata().get("deepteams.run", {}),
}))
"""


@pytest.mark.processes
def test_the_issue_script_runs_from_a_process_that_is_not_a_terminal(tmp_path: Path) -> None:
    """As from a Jupyter kernel: no terminal on any stream, a session of its own."""
    run_dir = tmp_path / "run"
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(run_dir)],
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300,
                       start_new_session=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["interactive"] is False
    assert got["status"] == "finished"
    assert abs(got["cost"] - got["ref_cost"]) <= 1e-9
    assert got["shape"] == [20, 10, 2]
    assert max(got["x_diff"], got["u_diff"], got["xbar_diff"]) <= 1e-9
    assert got["messages"] > 10 * 20  # at least every agent's state of every step
    assert any("/state" in t or "agent" in t for t in got["topics"]), got["topics"]
    assert got["summary_version"] == got["version"] == deepteams.__version__
    assert got["metadata"]["version"] == deepteams.__version__
    assert Path(got["run_dir"]) == run_dir
    # The MCAP metadata as another reader (mcap's own) sees it, and the header's library.
    from mcap.reader import make_reader

    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert meta["deepteams.run"]["version"] == deepteams.__version__
    assert header.library.startswith(f"deepteams.broker.recording.writer {deepteams.__version__};")
    from deepteams.version import commit

    if commit() is not None:  # a checkout: the commit the run came from (HEAD then, or before)
        sha = meta["deepteams.run"]["commit"]
        root = Path(deepteams.version.__file__).resolve().parents[2]
        assert subprocess.run(["git", "-C", str(root), "merge-base", "--is-ancestor", sha, "HEAD"],
                              capture_output=True, timeout=30).returncode == 0, sha
    # The figure of a run directory (plot used to refuse one: "Is a directory").
    fig = tmp_path / "fig.png"
    p = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "plot", str(run_dir),
                        "--out", str(fig)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_version_is_the_installed_one_and_the_command_prints_it() -> None:
    from importlib import metadata

    assert deepteams.__version__ == metadata.version("deepteams")
    p = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "--version"],
                       capture_output=True, text=True, timeout=60)
    assert (p.returncode, p.stdout.strip()) == (0, f"deepteams {deepteams.__version__}")


def test_load_names_what_is_wrong() -> None:
    sc = deepteams.load("example1-constrained", n=7, steps=9, overrides={"rhc.H": 3})
    assert (sc.n, sc.T, sc.rhc.H) == (7, 9, 3)
    with pytest.raises(ConfigError, match=r"overrides\['n'\].*did you mean 'team.n'"):
        deepteams.load("example1", overrides={"n": 5})
    with pytest.raises(ValueError, match=r"overrides\['rhc.h'\].*did you mean rhc.H"):
        deepteams.load("example1", overrides={"rhc.h": 5})
    with pytest.raises(ConfigError, match=r"given twice"):
        deepteams.load("example1", n=5, overrides={"team.n": 6})
    with pytest.raises(ConfigError, match=r"team.n: .*>= 1.*\(set by n=0\)"):
        deepteams.load("example1", n=0)
    with pytest.raises(TypeError, match="nn"):
        deepteams.load("example1", nn=5)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="did you mean example1-constrained"):
        deepteams.load("example1-constraned")
    assert deepteams.validate("example1-constrained") == []
    (problem,) = deepteams.validate("attack-dos", steps=10)
    assert problem.field == "attacks[0].start" and "(with steps=10, which sets team.T)" in str(problem)


def test_run_keywords_are_the_flags_and_a_wrong_one_is_named(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match=r"run\(\) got an unexpected keyword argument 'roundz'; "
                                        r"did you mean 'rounds'"):
        deepteams.run("example1", n=2, steps=2, roundz=3)
    with pytest.raises(ConfigError, match=r"^mode: expected one of broadcast, consensus, predicted"):
        deepteams.run("example1", n=2, steps=2, mode="gossip")
    with pytest.raises(ConfigError, match=r"^topology: "):
        deepteams.run("example1", n=2, steps=2, mode="consensus", topology="moebius")
    sc = deepteams.load("example1", n=2, steps=2)
    with pytest.raises(ConfigError, match=r"^n: .*loaded already"):
        deepteams.run(sc, n=3)
    assert not any(tmp_path.iterdir())  # nothing started


def test_solve_result_and_its_methods() -> None:
    a = deepteams.solve("example1", n=6, steps=8)
    b = deepteams.solve(deepteams.load("example1", n=6, steps=8), "centralized")
    assert a.x.shape == (8, 6, 2) and a.u.shape == (8, 6, 2) and a.xbar.shape == (8, 2)
    assert a.cost == pytest.approx(b.cost, rel=1e-9)  # the gauge is exact (Theorem 1)
    np.testing.assert_allclose(a.xbar, a.x.mean(axis=1), atol=1e-12)  # alpha_i = 1
    assert a.summary()["cost"] == a.cost
    with pytest.raises(ConfigError, match="^method: "):
        deepteams.solve("example1", "gradient")


def test_study_refuses_an_unknown_topology_before_it_runs(tmp_path: Path) -> None:
    """As the CLI does: it ran the rest of the grid (the unknown one's rows empty, an error)."""
    with pytest.raises(ConfigError, match=r"topologies: 'moebius' is not one of complete, ring"):
        deepteams.study("example1", n=4, steps=3, topologies=("moebius", "ring"), zenoh=False,
                        out=tmp_path / "s")
    assert not (tmp_path / "s").exists()


@pytest.mark.processes
def test_study_returns_its_rows_and_writes_study_json(tmp_path: Path) -> None:
    rows = deepteams.study("example1-constrained", n=6, steps=8, topologies=("ring",),
                           rounds=(1, 3), accel=("none",), out=tmp_path, zenoh_rounds=3)
    assert [r["topology"] for r in rows[:2]] == ["broadcast", "predicted"]
    assert {(r["source"], r["rounds"]) for r in rows if r["topology"] == "ring"} == {
        ("in-process", 1), ("in-process", 3), ("zenoh", 3)}
    zenoh = next(r for r in rows if r["source"] == "zenoh")
    assert zenoh["zenoh_cost_diff"] < 1e-9
    assert rows.out == tmp_path and (tmp_path / "study.csv").is_file()
    info = json.loads((tmp_path / "study.json").read_text())
    assert info["version"] == deepteams.__version__
    assert info["scenario"] == {"name": "example1-constrained", "arg": "example1-constrained",
                                "n": 6, "T": 8, "seed": 0}
    assert info["options"]["rounds"] == [1, 3] and info["options"]["accels"] == ["none"]
    assert info["rows"] == len(rows)
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="needs pandas"):
            _ = rows.df
    else:
        assert list(rows.df["topology"][:2]) == ["broadcast", "predicted"]


def test_top_level_names_and_a_light_import() -> None:
    for name in ("__version__", "load", "solve", "run", "read_run", "study", "ConfigError"):
        assert hasattr(deepteams, name), name
    with pytest.raises(AttributeError, match="no attribute 'lod'"):
        _ = deepteams.lod  # type: ignore[attr-defined]
    # import deepteams alone does not load numpy (deepteams.common.* imports it first).
    code = "import sys, deepteams; print('numpy' in sys.modules, deepteams.__version__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONWARNINGS": "ignore"}).stdout.split()
    assert out == ["False", deepteams.__version__]


@pytest.mark.processes
def test_a_run_with_overrides_records_the_scenario_that_ran(tmp_path: Path) -> None:
    """The recorder loads the scenario again from its text: the overrides must be in it. (The run
    in a fresh process, as every run of these tests: see the test below.)"""
    code = ("import deepteams, json, sys\n"
            "sc = deepteams.load('example1-constrained', n=6, steps=8, overrides={'cost.s': [1.0, 0.5]})\n"
            "s = deepteams.run(sc, out=sys.argv[1])\n"
            "print(json.dumps([s.status, s.cost, deepteams.solve(sc).cost]))\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                       timeout=300, stdin=subprocess.DEVNULL, start_new_session=True)
    assert p.returncode == 0, p.stderr[-3000:]
    status, cost, ref = json.loads(p.stdout)
    assert status == "finished" and abs(cost - ref) <= 1e-9
    s = deepteams.read_run(tmp_path).summary
    assert s["cost"] == cost
    p = subprocess.run([sys.executable, "-m", "deepteams.agents.cli", "analyze", str(tmp_path),
                        "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["cost"] == pytest.approx(cost, rel=1e-12)
    base = deepteams.solve("example1-constrained", n=6, steps=8).cost
    assert abs(base - cost) > 1.0  # another target: another scenario (analyze computed 139.6)


@pytest.mark.processes
@pytest.mark.parametrize("name", ["run", "read_run"])
def test_the_docstring_examples_of_run_and_read_run(name: str, tmp_path: Path) -> None:
    """Not doctests: a run forks its processes, which a test process that has opened Zenoh
    sessions itself must not do; each runs in a fresh process here."""
    import inspect
    import textwrap

    from deepteams.agents import api

    doc = inspect.getdoc(getattr(api, name))
    code = textwrap.dedent(doc.split("Example (the tests run it in a fresh process)::\n", 1)[1])
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300, stdin=subprocess.DEVNULL, start_new_session=True)
    assert p.returncode == 0, p.stderr[-3000:]


@pytest.mark.processes
def test_a_run_from_a_process_that_opened_zenoh_itself(tmp_path: Path) -> None:
    """A fork of a process whose Zenoh runtime runs hangs (the server never listened: 60 s);
    the run is then supervised from a fresh interpreter, and its errors still reach the caller."""
    code = ("import json, sys, zenoh, deepteams\n"
            "from deepteams.agents.api import zenoh_runtime_started\n"
            "before = zenoh_runtime_started()\n"
            "zenoh.open(zenoh.Config()).close()\n"
            "s = deepteams.run('example1', n=3, steps=4, out=sys.argv[1])\n"
            "try:\n"
            "    deepteams.run('example1', n=3, steps=4, agents_per_process=0, out=sys.argv[1] + '-c')\n"
            "    err = None\n"
            "except deepteams.ConfigError as exc:\n"
            "    err = exc.field\n"
            "print(json.dumps([before, zenoh_runtime_started(), s.status, s.cost,\n"
            "                  deepteams.solve('example1', n=3, steps=4).cost, err]))\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run")], capture_output=True,
                       text=True, timeout=300, stdin=subprocess.DEVNULL, start_new_session=True)
    assert p.returncode == 0, p.stderr[-3000:]
    before, after, status, cost, ref, err = json.loads(p.stdout)
    assert (before, after, status) == (False, True, "finished")
    assert abs(cost - ref) <= 1e-9
    assert err == "--agents-per-process"  # found by supervise, in the child
    assert deepteams.read_run(tmp_path / "run").summary["version"] == deepteams.__version__
