"""Numeric command-line values, checked when parsed: the flag named, exit 2, before anything
starts (argparse prints ``argument --step-timeout: expected seconds > 0, found 0``).

>>> seconds("2.5"), seconds_or_zero("0"), count(1)("3"), port("0")
(2.5, 0.0, 3, 0)
>>> seconds("nan")
Traceback (most recent call last):
...
argparse.ArgumentTypeError: expected a finite number of seconds > 0, found 'nan'
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["seconds", "seconds_or_zero", "positive", "probability", "count", "port", "run_id",
           "endpoint", "speed", "MIN_SPEED", "add_zenoh_config"]


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}")
    return value


def _checked(text: str, what: str, ok: Callable[[float], bool]) -> float:
    value = _number(text, what)
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}")
    return value


def seconds(text: str) -> float:
    """A duration > 0 (a timeout: 0 would step over every agent)."""
    return _checked(text, "a finite number of seconds > 0", lambda v: v > 0)


def seconds_or_zero(text: str) -> float:
    """A duration >= 0 (a pacing or a delay: 0 is none)."""
    return _checked(text, "a finite number of seconds >= 0", lambda v: v >= 0)


def positive(text: str) -> float:
    return _checked(text, "a finite number > 0", lambda v: v > 0)


MIN_SPEED = 1e-6  # a replay this slow takes 11 days a second of the run; slower overflowed


def speed(text: str) -> float:
    """A replay's time scale: 0 (as fast as possible) or at least MIN_SPEED."""
    return _checked(text, f"a time scale of 0 (as fast as possible) or >= {MIN_SPEED:g}",
                    lambda v: v == 0 or v >= MIN_SPEED)


def probability(text: str) -> float:
    return _checked(text, "a probability in (0, 1]", lambda v: 0 < v <= 1)


def count(minimum: int) -> Callable[[str], int]:
    """An integer >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, found {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, found {text!r}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def port(text: str) -> int:
    """A TCP port, 0 for a free one."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0..65535 (0: a free one), found {text!r}")
    return value


def endpoint(text: str) -> str:
    """A Zenoh endpoint, PROTOCOL/ADDRESS (tcp/HOST:PORT with a port in 0..65535)."""
    from deepteams.common.errors import ConfigError
    from deepteams.common.security.acl import endpoint_form

    try:
        return endpoint_form(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None


def run_id(text: str) -> str:
    """A run id: one word, a Zenoh key chunk and a folder name (deepteams.common.wire.Keys)."""
    from deepteams.common.errors import ProtocolError
    from deepteams.common.wire import Keys

    try:
        Keys(text)
    except ProtocolError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_zenoh_config(p: argparse.ArgumentParser) -> None:
    """``--zenoh-config FILE.json5`` on a command that opens Zenoh sessions."""
    from pathlib import Path

    p.add_argument("--zenoh-config", type=Path, metavar="FILE.json5",
                   help="your Zenoh configuration (as zenohd reads it), merged over deepteams' for "
                        "every session of the command, its forked processes too; 'mode' and "
                        "'access_control' are deepteams' own")
