"""Files that readers may open at any moment (summaries, reports, layouts, fault logs)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["replace_text"]


def replace_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically: into ``<name>.tmp`` beside it, then renamed over
    it, so a reader (or a crash) sees the old file or the new one, never half of one."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(p)
    except OSError:  # a full disk: no half-written .tmp left behind
        tmp.unlink(missing_ok=True)
        raise
    return p
