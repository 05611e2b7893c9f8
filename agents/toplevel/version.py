"""Which code made a result: the package version and, in a git checkout, the commit.

>>> from deepteams.version import __version__, provenance
>>> __version__ == provenance()["version"]
True
"""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["__version__", "commit", "provenance"]


def _version() -> str:
    try:
        return metadata.version("deepteams")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"


__version__ = _version()


@functools.cache
def commit() -> str | None:
    """The git commit of the source tree this package runs from, or None (an installed wheel,
    no git, not a checkout of deepteams)."""
    root = Path(__file__).resolve().parents[2]  # agents/toplevel/ -> the checkout
    if not (root / "pyproject.toml").is_file() or not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    sha = out.stdout.strip()
    return sha if len(sha) == 40 else None


def provenance() -> dict[str, str]:
    """``{"version": ..., "commit": ...}`` (commit only when known), as strings."""
    out = {"version": __version__}
    sha = commit()
    if sha:
        out["commit"] = sha
    return out
