"""The suite's prerequisites are checked before the first test: one message naming what is
missing (here: Node.js, hidden by an empty PATH), not failures in mid-suite, and no skips."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_missing_node_stops_the_run_before_any_test_with_one_message() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "tests/broker/test_foxglove_node.py"],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={"PATH": "/nonexistent"},
    )
    out = p.stdout + p.stderr
    assert p.returncode == 4, out[-2000:]
    assert "Node.js >= 18 with npm on PATH (missing: node, npm)" in out
    assert " passed" not in out and " failed" not in out and " skipped" not in out  # none ran


def test_deselecting_what_needs_node_runs_the_rest() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
         "tests/broker/test_foxglove_node.py", "-k", "timestamp"],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={"PATH": "/nonexistent"},
    )
    assert p.returncode == 0, (p.stdout + p.stderr)[-2000:]
    assert "1 passed" in p.stdout


def test_ci_run_is_valid_bash_and_installs_what_the_check_names() -> None:
    script = ROOT / ".ci" / "run"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True, timeout=60).returncode == 0
    text = script.read_text()
    for package in ("nodejs", "npm", "iproute2"):
        assert package in text
    assert text.rstrip().endswith(".venv/bin/pytest")  # then the README's test command
