"""The command-line contract of ``deepteams solve`` and ``deepteams plot`` (real subprocesses)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from tests_agents_procs import cli

from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``deepteams ARGS`` in a process of its own (a fork of the tests' launcher, as
    ``python -m deepteams.agents.cli ARGS`` would run it: tests_agents_procs.cli)."""
    return cli(*args, timeout=timeout)


def test_solve_json_is_one_object_with_the_contract_keys(tmp_path: Path) -> None:
    out = tmp_path / "t.npz"
    p = run("solve", "example1-constrained", "--n", "8", "--steps", "20", "--json",
            "--out", str(out))
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)  # exactly one JSON object, nothing else
    for key in ("cost", "max_violation", "n", "T", "method", "wall_s"):
        assert key in summary
    assert (summary["n"], summary["T"], summary["method"]) == (8, 20, "decomposed")
    assert summary["max_violation"] == 0.0
    with np.load(out) as f:
        assert f["x"].shape == (20, 8, 2) and f["u"].shape == (20, 8, 2)
        assert f["xbar"].shape == (20, 2)
        np.testing.assert_array_equal(f["u"][-1], 0.0)  # u_T = 0
    ref = simulate(load("example1-constrained", overrides={"team.n": 8, "team.T": 20}))
    assert summary["cost"] == pytest.approx(ref.cost, rel=1e-12)


@pytest.mark.parametrize("method", ["paper", "centralized"])
def test_solve_methods(method: str) -> None:
    p = run("solve", "example1", "--n", "5", "--steps", "10", "--method", method, "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["method"] == method


def test_invalid_input_exits_2_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(load("example1").source.replace("[team]", "[team]\nwidth = 3"))
    p = run("solve", str(bad), "--json")
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "team.width" in lines[0]
    p = run("solve", "no-such-scenario")
    assert p.returncode == 2 and "built-in" in p.stderr


def test_help_explains_every_option() -> None:
    p = run("solve", "--help")
    assert p.returncode == 0
    for opt in ("--method", "--json", "--out", "--n", "--steps"):
        assert opt in p.stdout
    assert run("--help").returncode == 0


def test_plot_writes_a_png(tmp_path: Path) -> None:
    npz = tmp_path / "a.npz"
    assert run("solve", "example1-attacked", "--n", "30", "--steps", "40", "--out",
               str(npz)).returncode == 0
    png = tmp_path / "a.png"
    p = run("plot", str(npz), "--out", str(png))
    assert p.returncode == 0, p.stderr
    from matplotlib import image

    img = image.imread(png)[..., :3]
    assert img.shape[:2] == (624, 768)  # plot_swarm: 6.4 x 5.2 in at 120 dpi
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    # The attacked robot's red path and the blue center of mass are drawn, not an empty frame.
    assert ((r > 0.7) & (g < 0.3) & (b < 0.3)).sum() > 200
    assert ((b > 0.6) & (r < 0.3)).sum() > 200


def test_a_misspelt_section4_key_exits_2_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "typo.toml"
    bad.write_text(load("cohesive").source.replace("weight = 2.0", "wieght = 2.0"))
    for command in (("solve", str(bad)), ("run", str(bad), "--n", "4", "--no-record")):
        p = run(*command)
        assert p.returncode == 2, p.stderr
        assert "features.cohesive.wieght" in p.stderr and "unknown key" in p.stderr


@pytest.mark.parametrize(("args", "field"), [
    (("--n", "1000000000"), "team.n"),
    (("--steps", "1000000000"), "team.T"),
    (("--n", "100000", "--steps", "100000"), "team.n"),
])
def test_a_size_that_cannot_fit_exits_2_before_allocating(args: tuple, field: str) -> None:
    """n = 10^9 used to end in a MemoryError traceback at 8 GB resident."""
    p = run("solve", "example1", *args, "--json")
    assert p.returncode == 2, p.stderr[-500:]
    assert p.stderr.startswith(f"deepteams solve: {field}: ") and "GiB" in p.stderr
    assert "Traceback" not in p.stderr
