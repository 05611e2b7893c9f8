"""Every numeric option of every command is checked when parsed: exit 2 naming the flag, before
anything starts (``--n`` and ``--steps`` by the scenario's own check, which names the flag too:
tests/agents/test_scenario_tools.py).

Before: ``--step-timeout 0`` gave a wrong result with exit 0 (20 stragglers, max |run - solve|
0.0197), ``--step-timeout nan`` killed the broker with a bare ValueError, ``--round-timeout -1``
failed the consensus agents' registration, ``--foxglove -1`` waited 30 s, and ``--period -1``,
``--restarts -1``, ``--timeout nan`` were taken silently."""

from __future__ import annotations

import pytest

from deepteams.agents.cli import main

RUN = ["run", "example1", "--n", "2", "--steps", "3"]
BAD = [
    (RUN, "--step-timeout", "0"), (RUN, "--step-timeout", "-1"), (RUN, "--step-timeout", "nan"),
    (RUN, "--round-timeout", "-1"), (RUN, "--foxglove", "-1"), (RUN, "--foxglove", "70000"),
    (RUN, "--period", "-1"), (RUN, "--period", "nan"), (RUN, "--restarts", "-1"),
    (RUN, "--timeout", "nan"), (RUN, "--timeout", "inf"), (RUN, "--agents-per-process", "0"),
    (RUN, "--rounds", "0"), (RUN, "--tol", "-1e-3"), (RUN, "--p", "1.5"), (RUN, "--knn", "0"),
    (RUN, "--radius", "0"),
    (["study", "example1"], "--rounds", "0"),
    (["broker", "example1", "--run", "r"], "--step-timeout", "nan"),
    (["broker", "example1", "--run", "r"], "--register-timeout", "0"),
    (["agent", "example1", "--run", "r"], "--id", "-1"),
    (["replay", "f.mcap"], "--speed", "-1"), (["replay", "f.mcap"], "--speed", "1e-300"),
    (["replay", "f.mcap"], "--delay", "-1"), (RUN, "--listen", "foo"),
    (RUN, "--listen", "tcp/127.0.0.1:99999"), (["agent", "example1", "--id", "0"], "--connect", "x:1"),
    (["record", "--run", "r", "--out", "f.mcap"], "--connect", "tcp/host"),
    (["record", "--run", "r", "--out", "f.mcap"], "--finish-timeout", "0"),
    (["plot", "example1", "--out", "f.png"], "--shown", "0"),
    (["broker", "example1"], "--run", ".."), (["agent", "example1", "--id", "0"], "--run", "a/b"),
    (["record", "--out", "f.mcap"], "--run", "*"), (RUN, "--run", "../escape"),
]


@pytest.mark.parametrize(("command", "flag", "value"), BAD, ids=[f"{c[0]} {f} {v}" for c, f, v in BAD])
def test_a_value_out_of_range_exits_2_naming_the_flag(command, flag, value, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*command, flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and "expected" in err and "Traceback" not in err, err


@pytest.mark.parametrize(("flag", "value", "want"), [
    ("--period", "0", 0.0), ("--restarts", "0", 0), ("--foxglove", "0", 0), ("--step-timeout", "0.5", 0.5),
])
def test_the_edge_of_each_range_is_accepted(flag, value, want) -> None:
    from deepteams.agents.cli import build_parser

    args = build_parser().parse_args([*RUN, flag, value])
    assert getattr(args, flag.lstrip("-").replace("-", "_")) == want


@pytest.mark.parametrize("value", ["abc", "0", "-1", "nan", "inf"])
def test_a_bad_recorder_drain_bound_exits_2_naming_the_variable(value, monkeypatch, tmp_path, capsys) -> None:
    """``DEEPTEAMS_RECORDER_FINISH_S`` (the recorder's drain bound, for fault studies and tests):
    anything but a number of seconds > 0 is refused before anything starts or is written."""
    from deepteams.agents.processes import RECORDER_FINISH_ENV

    monkeypatch.setenv(RECORDER_FINISH_ENV, value)
    monkeypatch.chdir(tmp_path)
    assert main(RUN) == 2
    err = capsys.readouterr().err
    assert f"{RECORDER_FINISH_ENV}: expected a number of seconds > 0, found {value!r}" in err, err
    assert list(tmp_path.iterdir()) == []  # no run directory


def test_the_recorder_drain_bound_is_taken_from_the_environment(monkeypatch) -> None:
    from deepteams.agents.processes import RECORDER_FINISH_ENV, RECORDER_FINISH_S, recorder_finish_s

    monkeypatch.delenv(RECORDER_FINISH_ENV, raising=False)
    assert recorder_finish_s(0) == RECORDER_FINISH_S
    monkeypatch.setenv(RECORDER_FINISH_ENV, " 2.5 ")
    assert recorder_finish_s(0) == 2.5 and recorder_finish_s(1000) > 2.5


def test_replay_speed_0_is_as_fast_as_possible_as_its_help_says() -> None:
    """The help (and replay()) said 0 = as fast as possible; the flag refused 0."""
    from deepteams.agents.cli import build_parser

    assert build_parser().parse_args(["replay", "f.mcap", "--speed", "0"]).speed == 0.0


@pytest.mark.parametrize("argv", [
    ["certs", "DIR", "--n", "4", "--agents-per-process", "0"],  # was taken as 1
    [*RUN, "--mode", "consensus", "--topology", "ring", "--rounds", "2", "--tol", "1e-3"],  # --tol ignored
    ["solve", "example1", "--out", ""], [*RUN, "--out="], ["plot", "example1", "--out", ""],
    ["plot", "example1", "--out", "fig.xyz"],  # matplotlib's ValueError traceback
    # A process the option acts on that the run does not have: served nothing, did nothing,
    # or (predicted mode, whose server is not restarted) failed the run.
    [*RUN, "--no-record", "--foxglove", "0"], [*RUN, "--no-record", "--nemesis", "kill-recorder@1"],
    [*RUN, "--mode", "consensus", "--rounds", "2", "--nemesis", "kill-server@1"],
    [*RUN, "--mode", "predicted", "--nemesis", "kill-server@1"],
    # Refused before the run claims its --out (it left DIR/state/supervisor.jnl behind)
    [*RUN, "--mode", "consensus", "--rounds", "2", "--nemesis", "bogus", "--out", "DIR"],
    [*RUN, "--mode", "consensus", "--rounds", "2", "--topology", "geometric", "--out", "DIR"],
    # the graph's own words and exit 1 ("needs radius=...; pass it to build()")
    ["agent", "example1", "--mode", "consensus", "--topology", "geometric", "--ids", "0-3", "--run", "r",
     "--connect", "tcp/127.0.0.1:7447", "--rounds", "2", "--out", "DIR"],
    ["broker", "example1", "--mode", "consensus", "--topology", "geometric", "--run", "r", "--rounds", "2",
     "--out", "DIR"],
    ["agent", "example1", "--mode", "consensus", "--topology", "geometric", "--id", "0", "--run", "r",
     "--connect", "tcp/127.0.0.1:7447", "--rounds", "2", "--out", "DIR"],
])
def test_what_would_be_ignored_or_written_elsewhere_is_refused(argv, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([a.replace("DIR", str(tmp_path / "c")) for a in argv]) == 2
    err = capsys.readouterr().err
    assert "expected" in err or "not both" in err or "needs --radius" in err, err
    assert "Traceback" not in err and list(tmp_path.iterdir()) == [], (err, list(tmp_path.iterdir()))


def test_study_refuses_an_unknown_topology_before_it_runs(tmp_path, capsys) -> None:
    """It ran the rest of the grid and exited 0 ("2 could not run ... unknown topology")."""
    with pytest.raises(SystemExit) as exc:
        main(["study", "example1", "--n", "4", "--steps", "3", "--topologies", "moebius", "ring",
              "--no-zenoh", "--out", str(tmp_path / "s")])
    assert exc.value.code == 2
    assert "argument --topologies: invalid choice: 'moebius'" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(("topology", "said"), [("erdos-renyi", "needs --p P"),
                                               ("edges", "needs an edge list")])
def test_study_refuses_a_topology_it_cannot_build_before_it_runs(topology, said, tmp_path, capsys) -> None:
    """Every row of it failed ("needs p=..."), the study exited 0."""
    assert main(["study", "example1", "--n", "4", "--steps", "3", "--topologies", "ring", topology,
                 "--no-zenoh", "--out", str(tmp_path / "s")]) == 2
    assert f"deepteams study: topologies: topology '{topology}' {said}" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_the_cli_knows_every_topology_the_graphs_build() -> None:
    from deepteams.agents.commands import TOPOLOGY_CHOICES
    from deepteams.common.model.graphs import TOPOLOGIES

    assert TOPOLOGY_CHOICES == TOPOLOGIES


def test_solve_says_where_it_wrote(tmp_path, capsys) -> None:
    """numpy adds .npz to another suffix: solve --out x.txt wrote x.txt.npz and said x.txt."""
    assert main(["solve", "example1", "--n", "2", "--steps", "3", "--out", str(tmp_path / "x.txt")]) == 0
    assert capsys.readouterr().out.rstrip().endswith(f"-> {tmp_path / 'x.txt.npz'}")
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt.npz"]


def test_plot_draws_1d_states_and_refuses_a_trajectory_of_other_shapes(tmp_path, capsys) -> None:
    """A trajectory of 1-D states raised IndexError in plot, one of 1-D arrays too."""
    import numpy as np

    from deepteams.common.runtime.results import save_trajectory

    T, n = 4, 3
    one = save_trajectory(tmp_path / "one.npz", np.ones((T, n, 1)), np.zeros((T, n, 1)), np.ones((T, 1)),
                          np.zeros((T, 1)), [], {})
    assert main(["plot", str(one), "--out", str(tmp_path / "one.png")]) == 0
    assert (tmp_path / "one.png").stat().st_size > 0
    np.savez(tmp_path / "flat.npz", x=np.ones(3), u=np.ones(3), xbar=np.ones(3))
    assert main(["plot", str(tmp_path / "flat.npz"), "--out", str(tmp_path / "flat.png")]) == 2
    err = capsys.readouterr().err
    assert "x: expected states of shape (T, n, d_x)" in err and "Traceback" not in err, err
