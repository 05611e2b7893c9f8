"""``docs/cli.md`` and ``docs/api.md``, generated from the ``deepteams`` parsers and the Python
API's docstrings, so that they cannot drift from them.

Regenerate with ``python -m deepteams.agents.clidoc > docs/cli.md`` and ``python -m
deepteams.agents.clidoc api > docs/api.md`` (a test compares).
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys

from deepteams.agents.cli import build_parser

__all__ = ["render", "render_api"]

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


API_HEADER = """# The Python API

Generated from the docstrings by `python -m deepteams.agents.clidoc api > docs/api.md`; do not
edit. `import deepteams` loads only the version; each name below loads the rest on first use.
Errors: `deepteams.ConfigError` (also a `ValueError`) names the field or keyword that is wrong;
an unknown keyword argument is Python's own `TypeError`, naming it.
"""

API = ("load", "validate", "solve", "run", "read_run", "plot", "study", "Solution", "RunSummary",
       "Run", "StudyResult")


def render_api() -> str:
    """The Markdown page of the API: each name's signature and docstring."""
    from deepteams.agents import api

    parts = [API_HEADER, "`deepteams.__version__`: the installed version.", ""]
    for name in API:
        obj = getattr(api, name)
        kind = "class" if inspect.isclass(obj) else "def"
        sig = "" if inspect.isclass(obj) else str(inspect.signature(obj, eval_str=True))
        parts += [f"## `deepteams.{name}`", "", "```python", f"{kind} {name}{sig}", "```", "",
                  _markdown(inspect.cleandoc(obj.__doc__ or "")), ""]
    return "\n".join(parts)


def _markdown(doc: str) -> str:
    """A docstring with its doctest examples fenced (``pycon``)."""
    out, fenced = [], False
    for line in doc.splitlines():
        if line.startswith(">>>") and not fenced:
            out.append("```pycon")
            fenced = True
        elif fenced and not line.strip():
            out.append("```")
            fenced = False
        out.append(line)
    if fenced:
        out.append("```")
    return "\n".join(out)


if __name__ == "__main__":
    sys.stdout.write(render_api() if sys.argv[1:] == ["api"] else render())
