"""Replay a recording onto Zenoh: the recorded payloads, byte for byte, at their original keys.

Only the raw channels (``raw/<key>``, or ``<key>/raw`` in older files; see
broker/recording/layout.py) are replayed, in log-time order, so a recording of a replay carries
exactly the original payloads; the derived ``/deepteams/...``
channels are not. Timing: a message recorded ``dt`` after the first one is published ``dt / speed``
after the replay starts (``speed`` 0 or infinity: as fast as possible). Liveliness tokens that
were recorded are declared and undeclared again at their times.

A run recorded in several segments (the recorder was restarted) is read segment after segment;
a message that a later segment holds again (same key, seq, stamp and bytes: what a restarted
recorder got from the publishers' caches; see broker/recording/dedup.py) is read, replayed and
analyzed once.
"""

from __future__ import annotations

import fnmatch
import math
import signal
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh

from deepteams.broker.recording.dedup import Seen
from deepteams.broker.recording.layout import LIVELINESS_SCHEMA_NAME, raw_key
from deepteams.broker.recording.reader import is_finished, open_reader, read_messages, reading
from deepteams.broker.recording.writer import RAW_SCHEMA_NAME, decode_raw
from deepteams.common.errors import ConfigError, LogError
from deepteams.common.runtime.bus import DEFAULT_ENDPOINT, make_config
from deepteams.common.security import Security, plain_endpoint, tls_endpoint

__all__ = ["RawSample", "iter_raw", "replay", "segments"]


@dataclass(frozen=True)
class RawSample:
    """One recorded sample: ``payload`` is None for a liveliness change (``alive`` says which)."""

    log_time_ns: int
    key: str
    payload: bytes | None
    alive: bool = True


def _wanted_topics(path: Path) -> set[str] | None:
    """Raw and liveliness topics from the summary of a finished file; None if there is none."""
    if not is_finished(path):
        return None
    with open(path, "rb") as f:
        summary = open_reader(f).get_summary()
    if summary is None:
        return None
    names = {sid: s.name for sid, s in summary.schemas.items()}
    return {c.topic for c in summary.channels.values()
            if names.get(c.schema_id) in (RAW_SCHEMA_NAME, LIVELINESS_SCHEMA_NAME)}


def iter_raw(path: str | Path, *, pattern: str | None = None, dedup: bool = True,
             seen: Seen | None = None) -> Iterator[RawSample]:
    """The recorded samples (raw payloads and liveliness changes), in log-time order per segment.

    ``pattern``: a shell-style glob on the key (``*`` also matches ``/``). ``dedup``: skip a
    payload that an earlier segment holds (a duplicate, see broker/recording/dedup.py);
    ``seen``: the :class:`Seen` to use (it counts the duplicates and conflicts; pass the same
    one to calls on successive segments).
    """
    seen = seen if seen is not None else Seen()
    for seg in segments(path):
        here: list[tuple[str, bytes]] = []
        for s in _iter_file(seg, pattern):
            if dedup and s.payload is not None:
                if not seen.first(s.key, s.payload, add=False):
                    continue
                here.append((s.key, s.payload))
            yield s
        for key, payload in here:  # from the next segment on, copies of these are duplicates
            seen.add(key, payload)


def segments(path: str | Path) -> list[Path]:
    """The MCAP files of a recording: ``path`` itself, or every ``*.mcap`` of a run directory
    (a run whose recorder was restarted spans several segments: run.mcap, run.1.mcap, ...),
    in the order they were written."""
    path = Path(path)
    if path.is_dir():
        def order(f: Path) -> tuple[int, str]:
            parts = f.name.split(".")
            return (int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else 0, f.name)

        files = sorted((f for f in path.glob("*.mcap") if f.is_file()), key=order)
        if not files:
            raise ConfigError(str(path), "no .mcap recording in this directory")
        return files
    if not path.is_file():
        raise ConfigError(str(path), "no such recording")
    return [path]


def _iter_file(path: Path, pattern: str | None) -> Iterator[RawSample]:
    with reading(path):  # a damaged file: a LogError naming it, never mcap's own traceback
        yield from _samples(path, pattern)


def _samples(path: Path, pattern: str | None) -> Iterator[RawSample]:
    for m in read_messages(path, topics=_wanted_topics(path)):
        key = raw_key(m.topic) if m.schema_name == RAW_SCHEMA_NAME else None
        if key is not None:
            sample = RawSample(m.log_time_ns, key, decode_raw(m.message))
        elif m.schema_name == LIVELINESS_SCHEMA_NAME:
            sample = RawSample(m.log_time_ns, m.topic, None, bool(m.message.get("alive")))
        else:
            continue
        if pattern is None or fnmatch.fnmatchcase(sample.key, pattern):
            yield sample


def replay(
    path: str | Path,
    *,
    speed: float = 1.0,
    loop: bool = False,
    topics: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    delay_s: float = 0.0,
    liveliness: bool = True,
    stop: threading.Event | None = None,
    security: Security | None = None,
) -> dict[str, int]:
    """Publish the recording at ``path``; returns the messages published per key (all passes).

    ``connect``: router endpoints to connect to as a client; without it the replay is itself a
    router listening on ``listen`` (default the standard endpoint), and ``delay_s`` gives
    subscribers time to connect. ``loop`` repeats until SIGINT/SIGTERM or ``stop``.
    ``security``: mutual TLS with that role's certificate (``tls/`` endpoints only; the default
    listen endpoint becomes the ``tls/`` twin of the standard one).
    """
    if not (isinstance(speed, int | float) and (speed == 0 or speed >= 1e-6)):  # also rejects NaN
        raise ConfigError("speed", f"expected a factor of 0 (as fast as possible) or >= 1e-6 (slower "
                                   f"overflows the clock), found {speed!r}")
    if not delay_s >= 0:
        raise ConfigError("delay", f"expected seconds >= 0, found {delay_s!r}")
    samples = [s for s in iter_raw(path, pattern=topics) if liveliness or s.payload is not None]
    if not any(s.payload is not None for s in samples):
        raise LogError(f"{path}: no recorded payloads{f' on keys matching {topics!r}' if topics else ''}; "
                       "was it written by the deepteams recorder?")
    scale = 0.0 if speed == 0 or math.isinf(speed) else 1e-9 / speed
    stop = stop if stop is not None else threading.Event()
    if not connect and not listen:
        listen = [tls_endpoint(DEFAULT_ENDPOINT) if security is not None else DEFAULT_ENDPOINT]
    for ep in connect or listen or []:
        option = "--connect" if connect else "--listen"
        if security is None:
            plain_endpoint(ep, option)
        else:
            tls_endpoint(ep, option, strict=True)
    conf = (make_config("client", connect=connect) if connect
            else make_config("router", listen=listen))
    if security is not None:
        security.apply(conf)
    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {sig: signal.signal(sig, lambda _s, _f: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _publish(conf, samples, scale, loop, delay_s, stop)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _publish(conf: zenoh.Config, samples: list[RawSample], scale: float, loop: bool, delay_s: float,
             stop: threading.Event) -> dict[str, int]:
    counts: dict[str, int] = defaultdict(int)
    with zenoh.open(conf) as session:
        publishers: dict[str, zenoh.Publisher] = {}
        tokens: dict[str, zenoh.LivelinessToken] = {}
        if delay_s:
            stop.wait(delay_s)
        while not stop.is_set():
            t0 = samples[0].log_time_ns
            start = time.monotonic()
            for s in samples:
                wait = start + (s.log_time_ns - t0) * scale - time.monotonic()
                if wait > 0 and stop.wait(wait):
                    break
                if s.payload is None:
                    _token(session, tokens, s)
                    continue
                pub = publishers.get(s.key)
                if pub is None:
                    pub = publishers[s.key] = session.declare_publisher(
                        s.key, congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(s.payload)
                counts[s.key] += 1
            if not loop:
                break
        # Do not close right after a burst: a query the router answers after the last put
        # (same priority, same link) means it has taken every message; then let links drain.
        last = next(s.key for s in reversed(samples) if s.payload is not None)
        for _reply in session.get(last, timeout=2.0):
            pass
        time.sleep(0.2)
        for token in tokens.values():
            token.undeclare()
        for pub in publishers.values():
            pub.undeclare()
    return dict(counts)


def _token(session: zenoh.Session, tokens: dict[str, zenoh.LivelinessToken], s: RawSample) -> None:
    if s.alive and s.key not in tokens:
        tokens[s.key] = session.liveliness().declare_token(s.key)
    elif not s.alive and s.key in tokens:
        tokens.pop(s.key).undeclare()
