"""Validation of scenario values: one place for matrices, vectors, numbers, keys and definiteness.

Every function raises a :class:`ConfigError` naming the field (``cost.R``,
``populations[1].Q``) and what was expected. :data:`PSD_TOL` is the one tolerance of every
positive (semi-)definiteness check, relative to the matrix's largest entry.

>>> matrix(2.0, "cost.R", (2, 2)).tolist()
[[2.0, 0.0], [0.0, 2.0]]
>>> matrix([1.0, 3.0], "cost.Q", (2, 2)).tolist()
[[1.0, 0.0], [0.0, 3.0]]
>>> check_keys({"wieght": 2.0}, {"graph", "weight"}, "features.cohesive")
Traceback (most recent call last):
...
deepteams.common.errors.ConfigError: features.cohesive.wieght: unknown key; allowed keys here: graph, weight
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from deepteams.common.errors import ConfigError, DimensionError

__all__ = ["PSD_TOL", "matrix", "vector", "symmetric", "require_psd", "number", "whole", "check_keys",
           "boolean", "string", "check_memory", "memory_bytes"]

PSD_TOL = 1e-10


def matrix(value: Any, field_name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A matrix of numbers (list of rows); with a square ``shape`` a number or a vector stands
    for a (scaled) diagonal."""
    try:
        m = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(field_name, "expected a matrix of numbers (list of rows)") from exc
    if m.ndim == 0 and shape is not None and shape[0] == shape[1]:
        m = m * np.eye(shape[0])
    if m.ndim == 1 and shape is not None and shape[0] == shape[1] and m.size == shape[0]:
        m = np.diag(m)  # a vector is read as a diagonal
    if m.ndim != 2:
        raise DimensionError(field_name, shape if shape else "(rows, cols)", m.shape)
    if shape is not None and m.shape != shape:
        raise DimensionError(field_name, shape, m.shape)
    if not np.isfinite(m).all():
        raise ConfigError(field_name, "entries must be finite numbers")
    return m


def vector(value: Any, field_name: str, size: int, *, allow_inf: bool = False) -> np.ndarray:
    """``size`` numbers; one number is repeated."""
    try:
        v = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(field_name, f"expected a list of {size} numbers") from exc
    if v.ndim == 0:
        v = np.full(size, float(v))
    if v.shape != (size,):
        raise DimensionError(field_name, (size,), v.shape)
    if np.isnan(v).any() or (not allow_inf and not np.isfinite(v).all()):
        raise ConfigError(field_name, "entries must be finite numbers")
    return v


def symmetric(m: np.ndarray, field_name: str) -> np.ndarray:
    if not np.allclose(m, m.T, atol=1e-12 * max(1.0, float(np.abs(m).max(initial=0.0)))):
        raise ConfigError(field_name, "must be symmetric")
    return 0.5 * m + 0.5 * m.T  # (m + m.T) / 2 overflowed at 1e308


def require_psd(m: np.ndarray, field_name: str, *, definite: bool, what: str = "") -> None:
    """Positive definite (``definite``) or semi-definite, to :data:`PSD_TOL` (Assumption 1)."""
    if m.size == 0:
        return
    lo = float(np.linalg.eigvalsh(0.5 * m + 0.5 * m.T).min())
    tol = PSD_TOL * max(1.0, float(np.abs(m).max()))
    if (definite and lo <= tol) or (not definite and lo < -tol):
        kind = "definite" if definite else "semi-definite"
        raise ConfigError(
            field_name, f"must be positive {kind}{what} (Assumption 1), smallest eigenvalue {lo:.3g}")


def number(value: Any, field_name: str, *, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(field_name, f"expected a number, found {value!r}")
    if not math.isfinite(float(value)):
        raise ConfigError(field_name, "expected a finite number")
    if minimum is not None and value < minimum:
        raise ConfigError(field_name, f"expected a number >= {minimum}, found {value}")
    return float(value)


def whole(value: Any, field_name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(field_name, f"expected an integer >= {minimum}, found {value!r}")
    if value < minimum:
        raise ConfigError(field_name, f"expected an integer >= {minimum}, found {value}")
    return value


def boolean(value: Any, field_name: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(field_name, f"expected true or false, found {value!r}")
    return value


def string(value: Any, field_name: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(field_name, f"expected a string, found {value!r}")
    return value


def check_keys(table: Any, allowed: set[str], where: str) -> dict[str, Any]:
    """The table itself; ConfigError naming the first unknown (misspelt) key."""
    if not isinstance(table, dict):
        raise ConfigError(where, "expected a table")
    unknown = sorted(set(table) - allowed)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"{prefix}{unknown[0]}", f"unknown key; allowed keys here: {', '.join(sorted(allowed))}"
        )
    return table


def memory_bytes() -> int:
    """Physical memory of this machine, in bytes."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError):  # pragma: no cover - not POSIX
        return 1 << 40


def check_memory(needed: float, field_name: str, what: str, *, share: float = 0.5) -> None:
    """ConfigError naming ``field_name`` when ``needed`` bytes exceed ``share`` of the memory.

    A size that cannot fit is a clear error (exit 2) before any allocation, not a MemoryError
    after gigabytes of swapping.
    """
    limit = share * memory_bytes()
    if needed > limit:
        raise ConfigError(field_name, f"{what} would need about {needed / 2**30:.3g} GiB; this machine "
                          f"has {memory_bytes() / 2**30:.3g} GiB (at most {share:.0%} of it is used)")
