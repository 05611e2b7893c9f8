"""The Python API: ``deepteams.load``, ``validate``, ``solve``, ``run``, ``read_run``, ``plot`` and
``study``.

What the commands do, for scripts and notebooks, with the same checks and errors (a
:class:`ConfigError`, also a ``ValueError``, that names the field or keyword)::

    >>> import deepteams
    >>> sc = deepteams.load("example1-constrained", n=10, steps=20)
    >>> ref = deepteams.solve(sc)
    >>> ref.x.shape, ref.max_violation
    ((20, 10, 2), 0.0)

``run`` starts one OS process per agent over Zenoh, as ``deepteams run`` does (a few seconds at
n = 10); ``read_run`` reads what a run wrote back.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deepteams.agents.scenario_tools import load_scenario, parse_overrides, problems
from deepteams.common.errors import ConfigError, DeepTeamsError, RunError
from deepteams.common.model.scenario import Scenario
from deepteams.common.simulate import simulate

__all__ = ["load", "solve", "run", "read_run", "study", "validate", "plot", "Scenario", "Solution",
           "RunSummary", "Run", "StudyResult", "ConfigError", "DeepTeamsError"]

METHODS = ("decomposed", "paper", "centralized")


def load(name_or_path: str | os.PathLike[str], *, n: int | None = None, steps: int | None = None,
         overrides: Mapping[str, Any] | None = None) -> Scenario:
    """A scenario: a built-in name or a TOML path, with ``n`` agents and ``steps`` steps if
    given, and ``overrides`` of dotted keys (``{"rhc.H": 5}``).

    >>> import deepteams
    >>> deepteams.load("example1", n=5, overrides={"rhc.H": 4}).rhc.H
    4
    >>> deepteams.load("example1", overrides={"n": 5})    # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    deepteams.common.errors.ConfigError: overrides['n']: ...; did you mean 'team.n'?
    >>> deepteams.load("example1", overrides={"rhc.h": 5})    # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    deepteams.common.errors.ConfigError: overrides['rhc.h']: ...; did you mean rhc.H? ...
    """
    if isinstance(name_or_path, Scenario):
        raise ConfigError("name_or_path", "this scenario is loaded already; give load() its name "
                                          "or file")
    merged = parse_overrides(overrides)
    origins = {k: f"overrides[{k!r}]" for k in merged}
    for word, key, value in (("n", "team.n", n), ("steps", "team.T", steps)):
        if value is None:
            continue
        if key in merged:
            raise ConfigError(word, f"given twice: {word}={value} and overrides[{key!r}]")
        merged[key], origins[key] = value, f"{word}={value}"
    return load_scenario(os.fspath(name_or_path), merged, origins)


def validate(name_or_path: str | os.PathLike[str], *, n: int | None = None,
             steps: int | None = None) -> list[ConfigError]:
    """Every problem of a scenario file at once, as ``deepteams validate`` lists them (empty:
    the file loads).

    >>> import deepteams
    >>> deepteams.validate("example1")
    []
    """
    given = [(key, word, v) for key, word, v in (("team.n", "n", n), ("team.T", "steps", steps))
             if v is not None]
    return problems(os.fspath(name_or_path), {key: v for key, _, v in given},
                    {key: f"{word}={v}" for key, word, v in given})


def _scenario(scenario: Scenario | str | os.PathLike[str], n: int | None,
              steps: int | None) -> Scenario:
    if isinstance(scenario, Scenario):
        if n is not None or steps is not None:
            word = "n" if n is not None else "steps"
            raise ConfigError(word, "this scenario is loaded already: give n and steps to "
                                    "deepteams.load, or pass the scenario's name here")
        return scenario
    return load(scenario, n=n, steps=steps)


@dataclass(frozen=True)
class Solution:
    """The in-process solution (``deepteams solve``): ``x`` (T, n, d_x), ``u`` (T, n, d_u),
    ``xbar`` (T, d_x), the team cost and the largest constraint violation."""

    scenario: Scenario
    method: str
    cost: float
    max_violation: float
    x: np.ndarray
    u: np.ndarray
    xbar: np.ndarray
    wall_s: float

    def summary(self) -> dict:
        """``deepteams solve --json``'s object."""
        return {"scenario": self.scenario.name, "n": self.scenario.n, "T": self.scenario.T,
                "method": self.method, "cost": self.cost, "max_violation": self.max_violation,
                "wall_s": self.wall_s}


def solve(scenario: Scenario | str | os.PathLike[str], method: str = "decomposed", *,
          n: int | None = None, steps: int | None = None) -> Solution:
    """Every agent in this process (the reference simulator); ``method`` is ``decomposed`` (the
    exact gauge), ``paper`` (Theorem 1 / Problems 3-4 as printed) or ``centralized``.

    >>> import deepteams
    >>> s = deepteams.solve("example1", n=10, steps=20)
    >>> round(s.cost, 6) == round(deepteams.solve("example1", "centralized", n=10, steps=20).cost, 6)
    True
    """
    if method not in METHODS:
        raise ConfigError("method", f"expected one of {', '.join(METHODS)}, found {method!r}")
    sc = _scenario(scenario, n, steps)
    res = simulate(sc, method)
    return Solution(scenario=sc, method=res.method, cost=float(res.cost),
                    max_violation=float(res.max_violation), x=res.x, u=res.u, xbar=res.xbar,
                    wall_s=float(res.wall_s))


class RunSummary(dict):
    """A run's summary (``RUN_DIR/summary.json``): a dict whose keys are also attributes
    (``.status``, ``.cost``, ``.n``, ...); ``.run_dir`` is a Path."""

    def __getattr__(self, name: str) -> Any:
        try:
            value = self[name]
        except KeyError:
            raise AttributeError(f"the run's summary has no field {name!r}; it has "
                                 f"{', '.join(sorted(self))}") from None
        return Path(value) if name == "run_dir" and value is not None else value

    def __dir__(self) -> list[str]:
        return sorted(set(super().__dir__()) | {k for k in self if k.isidentifier()})


def _run_parser() -> argparse.ArgumentParser:
    from deepteams.agents.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["run"]


# Keyword spellings of ``deepteams run``'s negative flags.
_POSITIVE = {"progress": "no_progress", "record": "no_record"}
_NOT_OPTIONS = {"scenario", "json", "func", "command", "help"}


def run_namespace(scenario: str, mode: str, out: Any, options: Mapping[str, Any],
                  function: str = "run") -> argparse.Namespace:
    """``deepteams run``'s parsed arguments with ``options`` (its flags as keywords: ``rounds=5``
    for ``--rounds 5``); an unknown keyword is a TypeError naming it, a value outside a flag's
    choices a ConfigError naming the keyword."""
    parser = _run_parser()
    actions = {a.dest: a for a in parser._actions if a.dest not in _NOT_OPTIONS}
    args = parser.parse_args([])
    args.scenario, args.json, args.no_progress = scenario, False, True
    for key, value in {"mode": mode, "out": out, **options}.items():
        dest = _POSITIVE.get(key, key)
        if dest not in actions:
            from deepteams.agents.scenario_tools import did_you_mean

            guess = did_you_mean(key, [*actions, *_POSITIVE])
            raise TypeError(f"{function}() got an unexpected keyword argument {key!r}"
                            + (f"; did you mean {guess!r}?" if guess else ""))
        if key in _POSITIVE:
            value = not value
        action = actions[dest]
        if action.choices is not None and value is not None and value not in action.choices:
            raise ConfigError(key, f"expected one of {', '.join(map(str, action.choices))}, "
                                   f"found {value!r}")
        if value is not None and action.type is Path:
            value = Path(value)
        setattr(args, dest, value)
    return args


def run(scenario: Scenario | str | os.PathLike[str], *, mode: str = "broadcast",
        out: str | os.PathLike[str] | None = None, **options: Any) -> RunSummary:
    """The distributed run (``deepteams run``): the cloud server and one OS process per agent
    over Zenoh on this machine, recorded to ``RUN_DIR/run.mcap``; returns the summary.

    ``mode`` is broadcast, consensus or predicted; ``out`` the run directory (default
    ``logs/<run id>``); ``options`` are ``deepteams run``'s flags as keywords (``n``, ``steps``,
    ``rounds``, ``topology``, ``restarts``, ``nemesis``, ``record``, ``progress``, ...; default
    ``progress=False``). The run forks its processes from this one (a Jupyter kernel works);
    from a process whose Zenoh runtime is already running (it opened a session itself), where
    a fork would hang, the run is supervised from a fresh process instead (about a second more).

    Example (the tests run it in a fresh process)::

        import deepteams, tempfile
        s = deepteams.run("example1", n=3, steps=4, record=False, out=tempfile.mkdtemp())
        assert (s.status, s.n, s.T) == ("finished", 3, 4)
        assert abs(s.cost - deepteams.solve("example1", n=3, steps=4).cost) < 1e-9
    """
    from deepteams.agents.commands import run_options
    from deepteams.agents.supervisor import supervise

    n, steps = options.pop("n", None), options.pop("steps", None)
    sc = _scenario(scenario, n, steps)
    name = sc.name if isinstance(scenario, Scenario) else os.fspath(scenario)
    args = run_namespace(name, mode, out, options)
    opts = run_options(args, sc)
    if not zenoh_runtime_started():
        return RunSummary(supervise(opts))
    return RunSummary(_supervise_in_a_fresh_process(opts))


# Zenoh's runtime threads (named by zenoh): once one runs, a forked child's session hangs.
_ZENOH_THREADS = re.compile(r"^(acc|app|net|rx|tx)-\d+$")


def zenoh_runtime_started() -> bool:
    """Whether this process runs Zenoh's runtime threads (it opened a session; they outlive
    it), read from /proc (False where there is none)."""
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return False
    for t in tasks:
        try:
            name = Path(f"/proc/self/task/{t}/comm").read_text().strip()
        except OSError:
            continue
        if _ZENOH_THREADS.match(name):
            return True
    return False


def _supervise_child(job: str) -> None:
    """In the fresh process: the pickled options in ``job``, the pickled outcome back there."""
    import pickle

    from deepteams.agents.supervisor import supervise

    with open(job, "rb") as f:
        opts = pickle.load(f)
    outcome: tuple
    try:
        outcome = ("summary", supervise(opts))
    except ConfigError as exc:  # its two-argument __init__ does not unpickle: sent as its parts
        outcome = ("config", exc.field, exc.problem)
    except BaseException as exc:  # noqa: BLE001 - handed to the caller as it is, if it can be
        try:
            outcome = ("error", pickle.loads(pickle.dumps(exc)))
        except Exception:  # noqa: BLE001
            outcome = ("error", RunError(f"{type(exc).__name__}: {exc}"))
    with open(job + ".out", "wb") as f:
        pickle.dump(outcome, f)


def _supervise_in_a_fresh_process(opts: Any) -> dict:
    """``supervise(opts)`` in a new interpreter (no inherited Zenoh runtime, and this program's
    ``__main__`` not imported again); Ctrl-C here is passed on, and the child's summary
    (``interrupted``) returned."""
    import pickle
    import signal
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory(prefix="deepteams-run-") as d:
        job = os.path.join(d, "job.pickle")
        with open(job, "wb") as f:
            pickle.dump(opts, f)
        code = f"from deepteams.agents.api import _supervise_child; _supervise_child({job!r})"
        blas = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                 env={**blas, **os.environ})  # as the command: one BLAS thread
        while True:
            try:
                child.wait()
                break
            except KeyboardInterrupt:
                child.send_signal(signal.SIGINT)  # it stops every process and summarizes
        try:
            with open(job + ".out", "rb") as f:
                kind, *value = pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError):
            raise RunError(f"the supervising process died (exit code {child.returncode})") from None
    if kind == "config":
        raise ConfigError(*value)
    if kind == "error":
        raise value[0]
    return value[0]


@dataclass
class Run:
    """What a run wrote, read back: ``summary`` (summary.json), ``x`` (T, n, d_x), ``u``
    (T, n, d_u), ``xbar`` (T, d_x) from trajectory.npz, and the recording's messages."""

    run_dir: Path
    summary: dict
    x: np.ndarray
    u: np.ndarray
    xbar: np.ndarray

    def recordings(self) -> list[Path]:
        """The MCAP segments, in the order they were written (run.mcap, run.1.mcap, ...)."""
        from deepteams.broker.replay import segments

        return segments(self.run_dir)

    def metadata(self) -> dict[str, dict[str, str]]:
        """The first segment's metadata records (``deepteams.run`` has ``version`` and
        ``commit``)."""
        from deepteams.broker.recording.reader import read_metadata

        return read_metadata(self.recordings()[0])

    def agent_states(self) -> dict[str, np.ndarray]:
        """Every agent state the recording holds, one row each whether it came as a State or
        in a group's Batch (``--agents-per-process``): ``step``, ``agent`` (N,), ``x``
        (N, d_x), ``u_prev`` (N, d_u), in the order recorded (whole arrays: a batch of 5000
        agents is 5000 rows, taken apart at numpy speed)."""
        from deepteams.broker.analysis import agent_rows

        return agent_rows(self.run_dir)

    def messages(self, topics: list[str] | None = None) -> Iterator[Any]:
        """The recorded messages, decoded, segment after segment: each has ``topic``,
        ``message`` (a dict), ``log_time_ns``, ``publish_time_ns``, ``schema_name`` and
        ``sequence``. ``topics`` keeps only those MCAP topics. A group's states are one
        message per step on ``.../group/<a>-<b>/batch`` (``x``: its agents' rows, row after
        row); :meth:`agent_states` reads States and batches alike."""
        from deepteams.broker.recording.reader import read_messages

        for segment in self.recordings():
            yield from read_messages(segment, topics=topics)


def read_run(run_dir: str | os.PathLike[str]) -> Run:
    """A run directory read back (what ``deepteams run --out RUN_DIR`` wrote).

    Example (the tests run it in a fresh process)::

        import deepteams, tempfile
        d = tempfile.mkdtemp()
        s = deepteams.run("example1", n=3, steps=4, out=d)
        r = deepteams.read_run(d)
        assert r.summary["cost"] == s.cost and r.x.shape == (4, 3, 2)
        assert r.summary["version"] == deepteams.__version__
        assert r.metadata()["deepteams.run"]["version"] == deepteams.__version__
        states = [m.message for m in r.messages()  # the decoded channels (raw/... the bytes)
                  if m.topic.startswith("deepteams/") and m.topic.endswith("/state")]
        assert len(states) == 3 * 4 and (states[0]["type"], len(states[0]["x"])) == ("State", 2)
        rows = r.agent_states()  # one row per agent and step, States and groups' batches alike
        assert rows["x"].shape == (3 * 4, 2) and sorted(set(rows["agent"].tolist())) == [0, 1, 2]
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise ConfigError("run_dir", f"{d} is not a directory")
    f = d / "summary.json"
    if not f.is_file():
        raise ConfigError("run_dir", f"{d} holds no summary.json: not a finished run directory")
    summary = json.loads(f.read_text())
    from deepteams.common.runtime.results import load_trajectory

    traj = load_trajectory(d / "trajectory.npz")
    return Run(run_dir=d, summary=summary, x=traj.x, u=traj.u, xbar=traj.xbar)


def plot(source: Solution | Run | Scenario | str | os.PathLike[str], out: str | os.PathLike[str], *,
         shown: int = 30, title: str | None = None) -> Path:
    """The paper's Figures 3/4 (``deepteams plot``): ``shown`` robot paths, the center of mass
    (blue dotted), the attacked robots (red dashed) and the target, as a PNG at ``out``.
    ``source``: a :class:`Solution`, a :class:`Run` or a run directory, or a scenario (solved
    here).

    >>> import deepteams, tempfile, os
    >>> f = deepteams.plot(deepteams.solve("example1-attacked", n=20, steps=30),
    ...                    os.path.join(tempfile.mkdtemp(), "fig3.png"))
    >>> f.read_bytes()[1:4]
    b'PNG'
    """
    from deepteams.agents.plotting import plot_swarm
    from deepteams.common.runtime.results import Trajectory, load_trajectory

    if isinstance(source, Run):
        source = source.run_dir
    if isinstance(source, (Scenario, str)) and not (isinstance(source, str) and Path(source).is_dir()):
        source = solve(source)
    if isinstance(source, Solution):
        sc = source.scenario
        traj = Trajectory(x=source.x, u=source.u, xbar=source.xbar, s=sc.s,
                          attacked=np.array(sc.attacked_agents, dtype=int),
                          meta={**source.summary(), "method": source.method})
    else:
        d = Path(source)
        if not (d / "trajectory.npz").is_file():
            raise ConfigError("source", f"{d} holds no trajectory.npz: not a run directory")
        traj = load_trajectory(d / "trajectory.npz")
    return plot_swarm(traj, out, shown=shown, title=title)


class StudyResult(list):
    """The study's rows (dicts with the columns of ``study.csv``), its folder ``out``, and
    ``df``, the rows as a pandas DataFrame (pandas is optional)."""

    out: Path

    @property
    def df(self) -> Any:
        try:
            import pandas
        except ImportError as exc:
            raise ImportError("StudyResult.df needs pandas (pip install pandas); the rows are "
                              "this list's dicts") from exc
        from deepteams.agents.study import COLUMNS

        return pandas.DataFrame(list(self), columns=list(COLUMNS))


def study(scenario: Scenario | str | os.PathLike[str], *, out: str | os.PathLike[str] | None = None,
          n: int | None = None, steps: int | None = None,
          topologies: tuple[str, ...] = ("ring", "grid", "star", "knn", "geometric"),
          rounds: tuple[int, ...] = (1, 2, 5, 10, 20, 50), weights: tuple[str, ...] = ("metropolis",),
          accel: tuple[str, ...] = ("none", "chebyshev"), knn: int = 4, radius: float = 0.6,
          p: float | None = None, zenoh: bool = True, zenoh_rounds: int | None = None,
          progress: bool = False, workers: int | None = None) -> StudyResult:
    """Communication versus consensus (``deepteams study``): the broadcast and predicted
    baselines, a grid of consensus configurations in process, and real Zenoh runs that check
    it; writes ``out/study.csv``, ``out/study.json`` and ``out/tradeoff.png`` (default
    ``out``: ``logs/study-<time>``).

    >>> import deepteams, tempfile
    >>> rows = deepteams.study("example1", n=6, steps=5, topologies=("ring",), rounds=(1, 5),
    ...                        zenoh=False, out=tempfile.mkdtemp())
    >>> [(r["topology"], r["rounds"]) for r in rows][:3]
    [('broadcast', 0), ('predicted', 0), ('ring', 1)]
    """
    from deepteams.agents.study import StudyOptions, run_study
    from deepteams.common.model.graphs import TOPOLOGIES

    sc = _scenario(scenario, n, steps)
    folder = Path(out) if out is not None else Path("logs") / time.strftime("study-%Y%m%d-%H%M%S")
    for word, values, allowed in (("weights", weights, ("metropolis", "max-degree", "best-constant",
                                                          "fastest")),
                                  ("accel", accel, ("none", "chebyshev")),
                                  ("topologies", topologies, TOPOLOGIES)):
        bad = [v for v in values if v not in allowed]
        if bad:
            raise ConfigError(word, f"{bad[0]!r} is not one of {', '.join(allowed)}")
    if isinstance(scenario, Scenario):  # the real runs load it again: from its own TOML text
        if zenoh and not sc.source:
            raise ConfigError("scenario", "has no TOML text for the real runs; give its name or "
                                          "file, or zenoh=False")
        folder.mkdir(parents=True, exist_ok=True)
        scenario_arg = str(folder / "scenario.toml")
        Path(scenario_arg).write_text(sc.source)
        overrides = ("--n", str(sc.n), "--steps", str(sc.T))
    else:
        scenario_arg = os.fspath(scenario)
        overrides = tuple(a for flag, v in (("--n", n), ("--steps", steps)) if v is not None
                          for a in (flag, str(v)))
    rows = run_study(StudyOptions(
        scenario=sc, scenario_arg=scenario_arg, out=folder, topologies=tuple(topologies),
        rounds=tuple(rounds), weights=tuple(weights),
        accels=tuple(None if a == "none" else a for a in accel), knn=knn, radius=radius, p=p,
        zenoh=zenoh, zenoh_rounds=zenoh_rounds, progress=progress, overrides=overrides,
        workers=workers,
    ))
    result = StudyResult(rows)
    result.out = folder
    return result
