"""Scenario tooling and the CLI's consistency: ``scenarios list|show``, ``validate``, "did you
mean", overrides named by their flag, the built-ins in ``--help`` (real subprocesses)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
from tests_agents_procs import cli

from deepteams.agents.cli import build_parser
from deepteams.common.model.scenario import builtin_names


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``deepteams ARGS`` in a process of its own (a fork of the tests' launcher, as
    ``python -m deepteams.agents.cli ARGS`` would run it: tests_agents_procs.cli)."""
    return cli(*args, timeout=timeout)


def test_scenarios_list_names_every_builtin_with_one_line() -> None:
    p = run("scenarios", "list")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert [line.split()[0] for line in lines] == builtin_names()
    assert all(len(line.split(maxsplit=1)) == 2 for line in lines)  # a name and a description
    listed = json.loads(run("scenarios", "list", "--json").stdout)
    assert [r["name"] for r in listed] == builtin_names()
    assert dict((r["name"], r["description"]) for r in listed)["example1-constrained"] \
        == "Example 1, constrained case (Figure 4)"


def test_a_shown_builtin_is_a_file_that_costs_what_the_builtin_does(tmp_path: Path) -> None:
    mine = tmp_path / "f.toml"
    p = run("scenarios", "show", "example1-constrained")
    assert p.returncode == 0, p.stderr
    mine.write_text(p.stdout)
    costs = []
    for source in (str(mine), "example1-constrained"):
        s = run("solve", source, "--json")
        assert s.returncode == 0, s.stderr
        costs.append(json.loads(s.stdout)["cost"])
    assert costs[0] == costs[1]
    p = run("scenarios", "show", "exampel1")
    assert p.returncode == 2 and "did you mean example1?" in p.stderr


def test_a_misspelt_key_is_answered_with_did_you_mean(tmp_path: Path) -> None:
    f = tmp_path / "h.toml"
    text = run("scenarios", "show", "example1-constrained").stdout
    f.write_text(re.sub(r"^H = 10$", "h = 10", text, flags=re.M))
    for command in ("solve", "validate"):
        p = run(command, str(f))
        assert p.returncode == 2
        assert "rhc.h: unknown key; did you mean H?" in p.stderr, p.stderr
    f.write_text(run("scenarios", "show", "example1").stdout.replace("[cost]", "[costs]"))
    p = run("solve", str(f))
    assert p.returncode == 2 and "costs: unknown key; did you mean cost?" in p.stderr, p.stderr


def test_validate_reports_every_problem_at_once(tmp_path: Path) -> None:
    text = run("scenarios", "show", "example1-constrained").stdout
    bad = re.sub(r"^H = 10$", "H = 0\nlamda = 0.3", text.replace("seed = 0", "seed = 0\ncolor = 'red'"),
                 flags=re.M)
    f = tmp_path / "bad.toml"
    f.write_text(bad)
    p = run("validate", str(f))
    assert p.returncode == 2
    fields = [line.split(": ")[1] for line in p.stderr.splitlines()]
    assert fields == ["color", "rhc.lamda", "rhc.H"], p.stderr
    got = json.loads(run("validate", str(f), "--json").stdout)
    assert got["valid"] is False and [e["field"] for e in got["problems"]] == fields
    ok = tmp_path / "ok.toml"
    ok.write_text(text)
    p = run("validate", str(ok), "--n", "5")
    assert p.returncode == 0 and "valid (example1-constrained, n=5, T=100" in p.stdout, p.stderr


def test_an_override_is_named_by_the_flag_that_set_it() -> None:
    p = run("solve", "attack-dos", "--steps", "10")
    assert p.returncode == 2
    assert p.stderr.startswith("deepteams solve: attacks[0].start: ")
    assert "(with --steps 10, which sets team.T)" in p.stderr
    p = run("solve", "example1", "--n", "0")
    assert p.returncode == 2 and "team.n: " in p.stderr and "(set by --n 0)" in p.stderr


def _help(sub, command: str) -> str:
    """A command's help on one line (argparse wraps after hyphens: rejoined)."""
    return re.sub(r"-\s+", "-", " ".join(sub.choices[command].format_help().split()))


def test_help_lists_the_installed_builtins_and_every_nemesis_item() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if hasattr(a, "choices") and isinstance(a.choices, dict))
    for command in ("solve", "run", "study", "broker", "agent", "validate"):
        assert all(name in _help(sub, command) for name in builtin_names()), command
    run_help = _help(sub, "run")
    for item in ("kill-agents=", "kill-agent=", "pause-agent=", "kill-server@", "kill-recorder@"):
        assert item in run_help, item


def test_one_meaning_per_flag_accel_takes_none_in_run_and_study() -> None:
    parser = build_parser()
    assert parser.parse_args(["run", "--mode", "consensus", "--accel", "none"]).accel == "none"
    assert parser.parse_args(["run"]).accel == "none"
    assert parser.parse_args(["study", "--out", "x", "--accel", "none"]).accel == ["none"]
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--accel", "nesterov"])


def test_analyze_refuses_a_file_that_is_not_mcap_with_exit_2(tmp_path: Path) -> None:
    f = tmp_path / "notes.mcap"
    f.write_text("not a recording\n")
    p = run("analyze", str(f))
    assert p.returncode == 2
    assert "not an MCAP file" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("name", builtin_names())
def test_to_toml_writes_back_what_was_read(name: str) -> None:
    import tomllib

    from deepteams.agents.scenario_tools import to_toml
    from deepteams.common.model.scenario import load, load_text
    from deepteams.common.simulate import simulate

    sc = load(name, overrides={"team.n": 10})
    data = tomllib.loads(sc.source)
    assert tomllib.loads(to_toml(data)) == data
    again = load_text(to_toml(data), name=name, overrides={"team.n": 10})
    assert simulate(again).cost == simulate(sc).cost


def test_a_misspelt_command_is_answered_with_did_you_mean() -> None:
    p = run("slove", "example1")
    assert p.returncode == 2
    assert p.stderr.startswith("deepteams: unknown command 'slove'; did you mean solve?")
    p = run("scenario", "list")
    assert p.returncode == 2 and "did you mean scenarios?" in p.stderr


def _variant(name: str, old: str, new: str) -> str:
    text = run("scenarios", "show", name).stdout
    assert re.search(old, text, re.M), old
    return re.sub(old, new, text, count=1, flags=re.M)


BAD = {  # what a review found validate called valid, or solve and run answered with a traceback
    "s-string": ("example1-constrained", r"^s = .*$", 's = "abc"', "cost.s"),
    "x0-ragged": ("example1-constrained", r"^x0 = .*$", "x0 = [[1.0, 2.0], [3.0]]", "agents.x0"),
    "overlap": ("leader-follower", r"^# no `agents`.*$", "agents = [0, 1]", "populations[1].agents"),
    "set-s-nan": ("cohesive", r"^cohesive = .*$", 'cohesive = { graph = "ring", weight = 2.0 }\n\n'
                  "[[features.sets]]\nalpha = 1.0\ns = [nan, 0.0]", "features.sets[0].s"),
    "rounds-1e9": ("example1-constrained", r"^H = 10$", "H = 10\nrounds = 1000000000",
                   "rhc.rounds"),  # passed validate; solve never ended
    "edge-nan": ("cohesive", r"^cohesive = .*$", "cohesive = { graph = [[0, 1, nan]], weight = 2.0 }",
                 "features.cohesive.graph[0]"),
    "gain-1e300": ("structural", r"^gain = -0.2 .*$", "gain = -1e300",  # numpy's ValueError in solve
                   "structural.actions"),
    "cohesive-W-1e308": ("cohesive", r"^cohesive = .*$",  # overflow warnings before the error
                         'cohesive = { graph = "ring", weight = 2.0, W = [[1e308, 0.0], [0.0, 1.0]] }',
                         "features.cohesive"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_validate_refuses_what_solve_refuses_and_neither_raises(case: str, tmp_path: Path) -> None:
    name, old, new, field = BAD[case]
    f = tmp_path / f"{case}.toml"
    f.write_text(_variant(name, old, new))
    for argv in (["validate", str(f)], ["solve", str(f), "--out", str(tmp_path / "x.npz")]):
        p = run(*argv)
        assert p.returncode == 2 and f"{field}:" in p.stderr and "Traceback" not in p.stderr, (argv, p.stderr)
        assert "Warning" not in p.stderr, p.stderr


@pytest.mark.parametrize(("name", "old", "new"), [
    ("structural", r"^gain = -0.2 .*$", "gain = -1.2e153"),  # terms finite, the recursion not
    ("structural", r"^A = .*$", "A = [[1e50, 0.0], [0.0, 1e50]]"),  # cho_solve's traceback
    ("example1", r"^Q = .*$", "Q = [[1e308, 0.0], [0.0, 1.0]]"),  # cost=nan, exit 0
    ("example1", r"^B = .*$", "B = [[1e160, 0.0], [0.0, 1e160]]"),  # S = inf: gains 0, exit 0
])
def test_solve_refuses_weights_whose_recursion_overflows(name: str, old: str, new: str,
                                                         tmp_path: Path) -> None:
    """Weights or dynamics that keep the cost's terms finite but overflow the Riccati recursion:
    numpy's "array must not contain infs or NaNs" traceback after RuntimeWarnings (the feature
    models), or a solve that said cost=nan and exited 0 (the base model)."""
    f = tmp_path / "big.toml"
    f.write_text(_variant(name, old, new))
    p = run("solve", str(f), "--out", str(tmp_path / "x.npz"))
    assert p.returncode == 2 and "cost: the Riccati recursion overflows" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and "Warning" not in p.stderr, p.stderr


def test_a_binary_file_is_not_a_scenario(tmp_path: Path) -> None:
    f = tmp_path / "run.mcap"
    f.write_bytes(b"\x89MCAP0\r\n\xff\xfe" * 10)
    for argv in (["validate", str(f)], ["solve", str(f)]):
        p = run(*argv)
        assert p.returncode == 2 and "not UTF-8 text" in p.stderr and "Traceback" not in p.stderr, p.stderr
