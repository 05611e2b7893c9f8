"""deepteams: receding horizon control of very large swarms as deep structured teams."""

from __future__ import annotations

from deepteams.version import __version__

__all__ = ["__version__"]
