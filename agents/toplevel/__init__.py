"""deepteams: receding horizon control of very large swarms as deep structured teams.

The Python API (see :mod:`deepteams.agents.api` for each function's example)::

    import deepteams
    sc = deepteams.load("example1-constrained", n=10, steps=20)
    ref = deepteams.solve(sc)                  # every agent in this process
    s = deepteams.run(sc, out="logs/mine")     # one OS process per agent over Zenoh
    r = deepteams.read_run(s.run_dir)          # r.x equals ref.x; r.messages() the recording

This module stays light: ``import deepteams.common.x`` imports it first, so the API is loaded
on first use of one of its names.
"""

from __future__ import annotations

from typing import Any

from deepteams.version import __version__

__all__ = ["__version__", "load", "solve", "run", "read_run", "study", "validate", "plot", "ConfigError",
           "DeepTeamsError", "Scenario", "Solution", "RunSummary", "Run", "StudyResult"]

_API = set(__all__) - {"__version__"}


def __getattr__(name: str) -> Any:
    if name in _API:
        from deepteams.agents import api

        return getattr(api, name)
    raise AttributeError(f"module 'deepteams' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _API)
