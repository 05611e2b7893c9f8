"""The security tests' helpers (sessions.py) live beside them (importlib mode has no packages)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
