"""The README is a front door that keeps its word: short, its two first commands unchanged, every
``deepteams`` command in it accepted by the parser, the cheap ones run for real, the Python
example run as a script, every link there; docs/cli.md is what the parsers say."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

import deepteams
from deepteams.agents.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BIN = Path(sys.executable).parent
FIRST_TWO = [
    "python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/deepteams run",
    "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/pytest",
]
# Commands of the README too long for a test (n = 100 for seconds to minutes); the parser still
# checks them. A new command is either cheap (it runs below) or listed here.
EXPENSIVE = {
    "deepteams run example1-constrained --foxglove 8765 --period 0.1",
    "deepteams study example1-constrained --out study",
    "deepteams run example1-constrained --n 10000 --agents-per-process 500 --steps 20 --no-progress",
}
MAX_N, MAX_STEPS = 10, 30


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", README, flags=re.S | re.M)


def _command_blocks() -> list[list[str]]:
    """The ``deepteams`` commands of each bash block after the first, block by block."""
    return [[line.strip() for line in block.splitlines() if line.strip().startswith("deepteams ")]
            for block in _blocks("bash")[1:]]


def _commands() -> list[str]:
    return [line for block in _command_blocks() for line in block]


def _cheap(line: str) -> bool:
    words = shlex.split(line.split(">")[0])
    if words[1] != "run":
        return words[1] != "study"
    opts = dict(zip(words, [*words[1:], ""], strict=True))
    return int(opts.get("--n", 100)) <= MAX_N and int(opts.get("--steps", 100)) <= MAX_STEPS


def test_the_readme_is_short_and_opens_with_the_two_commands() -> None:
    lines = README.splitlines()
    assert len(lines) <= 250, len(lines)
    assert _blocks("bash")[0].splitlines() == FIRST_TWO
    assert lines[2:6] == ["```bash", *FIRST_TWO, "```"]


def test_every_readme_command_parses() -> None:
    parser = build_parser()
    commands = _commands()
    assert len(commands) >= 10
    for line in commands:
        words = shlex.split(line.split(">")[0])
        try:
            parser.parse_args(words[1:])
        except SystemExit as exc:
            pytest.fail(f"README command refused by the parser ({exc.code}): {line}")
    assert {c for c in commands if not _cheap(c)} == EXPENSIVE


@pytest.mark.processes
def test_the_readme_cheap_commands_run(tmp_path: Path) -> None:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}

    def run_block(lines: list[str]) -> list[tuple[str, int, str]]:
        """One block's commands in order, as a reader pastes it (a line may read what an earlier
        one wrote, e.g. mine.toml); the blocks are independent of each other."""
        done = []
        for line in lines:
            p = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True,
                               text=True, timeout=300, stdin=subprocess.DEVNULL)
            done.append((line, p.returncode, p.stderr[-2000:]))
            if p.returncode != 0:
                break
        return done

    blocks = [[line for line in block if _cheap(line)] for block in _command_blocks()]
    # Two blocks at a time (two cores), the longest first.
    blocks.sort(key=lambda b: -sum(3 if shlex.split(line)[1] == "run" else 1 for line in b))
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = [r for done in pool.map(run_block, [b for b in blocks if b]) for r in done]
    for line, code, err in results:
        assert code == 0, f"{line}\n{err}"
    ran = len(results)
    assert ran >= 8
    assert (tmp_path / "fig4.png").read_bytes()[:4] == b"\x89PNG"
    assert "[rhc]" in (tmp_path / "mine.toml").read_text()


@pytest.mark.processes
def test_the_readme_python_example_runs_as_a_script(tmp_path: Path) -> None:
    (code,) = _blocks("python")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300, stdin=subprocess.DEVNULL, start_new_session=True)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (tmp_path / "logs" / "api-demo" / "summary.json").is_file()
    assert (tmp_path / "logs" / "api-study" / "study.json").is_file()
    assert (tmp_path / "fig.png").read_bytes()[:4] == b"\x89PNG"


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_link_of_the_readme_and_docs_is_there_and_inside_the_repository() -> None:
    for page in _pages():
        text = page.read_text()
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path = (page.parent / target).resolve()
            assert path.is_relative_to(ROOT) and path.exists(), f"{page.name}: {target}"
        assert "../shared" not in text, page.name  # a file outside the repository


def test_docs_cli_and_api_are_what_the_parsers_and_docstrings_say() -> None:
    from deepteams.agents.clidoc import render, render_api

    assert (ROOT / "docs" / "cli.md").read_text() == render(), \
        "regenerate: python -m deepteams.agents.clidoc > docs/cli.md"
    assert (ROOT / "docs" / "api.md").read_text() == render_api(), \
        "regenerate: python -m deepteams.agents.clidoc api > docs/api.md"


def test_license_and_citation_agree_with_the_package() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"] == "MIT"
    assert (ROOT / "LICENSE").read_text().startswith("MIT License\n")
    cff = (ROOT / "CITATION.cff").read_text()
    assert f'\nversion: "{deepteams.__version__}"\n' in cff
    assert "cff-version: 1.2.0" in cff and "preferred-citation:" in cff
    assert "Receding Horizon Control in Deep Structured Teams" in cff
