"""``docs/cli.md``, generated from the ``deepteams`` parsers, so that it cannot drift from them.

Regenerate with ``python -m deepteams.agents.clidoc > docs/cli.md`` (a test compares).
"""

from __future__ import annotations

import argparse
import os
import sys

from deepteams.agents.cli import build_parser

__all__ = ["render"]

WIDTH = "100"  # columns of the help text, whatever the terminal

HEADER = """# The `deepteams` command

Generated from the parsers by `python -m deepteams.agents.clidoc > docs/cli.md`; do not edit.
Exit codes: 0 success, 2 invalid input (one line on stderr naming the field or flag), 1 a run
that failed or was stopped, 130 interrupted. `deepteams --version` prints the version.
"""


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return list(action.choices.items())
    return []


def render() -> str:
    """The Markdown page: each command's ``--help``, subcommands after their command."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        parser = build_parser()
        parts = [HEADER, "```text", parser.format_help().rstrip(), "```", ""]

        def add(name: str, p: argparse.ArgumentParser) -> None:
            parts.extend([f"## `deepteams {name}`", "", "```text", p.format_help().rstrip(), "```", ""])
            for sub, q in _subcommands(p):
                add(f"{name} {sub}", q)

        for name, p in _subcommands(parser):
            add(name, p)
        return "\n".join(parts)
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


if __name__ == "__main__":
    sys.stdout.write(render())
