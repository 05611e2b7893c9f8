"""examples/: each script runs, at small n, and writes what it says (real processes)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.processes
def test_paper_figures_at_small_n(tmp_path: Path) -> None:
    out = tmp_path / "figures"
    p = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "paper_figures.py"), "--n", "6", "--steps", "10",
         "--out", str(out), "--topologies", "ring", "--rounds", "1", "3"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    for png in ("fig3.png", "fig4.png", "study/tradeoff.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG", png
    lines = p.stdout.splitlines()
    assert lines[0].startswith(f"{out / 'fig3.png'}: example1-attacked, cost ")
    assert lines[1].startswith(f"{out / 'fig4.png'}: example1-constrained-attacked, cost ")
    assert "max violation 0" in lines[1]  # the constrained run keeps |u_i| <= 0.2
    assert (out / "study" / "study.json").is_file()
    with open(out / "study" / "study.csv") as f:
        assert sum(1 for line in f if line.startswith("zenoh,ring,")) == 1  # the real check ran
