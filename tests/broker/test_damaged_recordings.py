"""Damaged recordings (truncated, bit-flipped, zeroed, garbage) given to analyze, plot, replay's
reader and log recover: a clear error or what could be read, never a traceback, never a hang.
Before: 8 of 112 CLI tries ended in raw tracebacks (UnicodeDecodeError, mcap's
RecordLengthLimitExceeded), and replay's reader let 11 of 60 damaged files through as mcap's own
exceptions (EndOfFile, KeyError, UnicodeDecodeError)."""

from __future__ import annotations

import contextlib
import io
import os
import random
import signal
from pathlib import Path

import pytest
from tests_agents_procs import run_json

from deepteams.agents.cli import main
from deepteams.broker.replay import iter_raw
from deepteams.common.errors import DeepTeamsError

pytestmark = pytest.mark.processes


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("damaged") / "run"
    run_json("run", "example1-constrained", "--n", "4", "--steps", "20", "--out", str(out))
    return (out / "run.mcap").read_bytes()


def _variants(src: bytes, seed: int, count: int) -> list[tuple[str, bytes]]:
    rng = random.Random(seed)
    out: list[tuple[str, bytes]] = [("empty", b""), ("magic only", src[:8]), ("garbage", os.urandom(3000))]
    for k in range(count):
        b = bytearray(src)
        if k % 3 == 0:
            out.append(("truncated", bytes(b[: rng.randrange(1, len(b))])))
            continue
        if k % 3 == 1:
            for _ in range(rng.randrange(1, 30)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            out.append(("bit-flipped", bytes(b)))
        else:
            a = rng.randrange(len(b))
            b[a:a + 3000] = bytes(len(b[a:a + 3000]))
            out.append(("zeroed", bytes(b)))
    return out


class _Hang(Exception):
    pass


def _bounded(seconds: int):
    def alarm(*_):
        raise _Hang

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    return old


def test_the_readers_say_damaged_and_never_leak_mcaps_errors(recording: bytes, tmp_path: Path) -> None:
    escaped = []
    for i, (kind, data) in enumerate(_variants(recording, 11, 150)):
        f = tmp_path / f"v{i}.mcap"
        f.write_bytes(data)
        old = _bounded(20)
        try:
            sum(1 for _ in iter_raw(f))
        except DeepTeamsError:
            pass
        except Exception as exc:  # noqa: BLE001 - what the test looks for
            escaped.append((kind, i, type(exc).__name__, str(exc)[:80]))
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
    assert escaped == []


def test_the_commands_give_a_clear_error_or_what_they_read(recording: bytes, tmp_path: Path) -> None:
    bad = []
    for i, (kind, data) in enumerate(_variants(recording, 7, 21)):
        f = tmp_path / f"v{i}.mcap"
        f.write_bytes(data)
        for cmd in (["analyze", str(f)], ["analyze", str(f), "--json"],
                    ["plot", str(f), "--out", str(tmp_path / f"v{i}.png")],
                    ["log", "recover", str(f), "--out", str(tmp_path / f"v{i}.rec.mcap")]):
            err, out = io.StringIO(), io.StringIO()
            old = _bounded(30)
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                    code = main(cmd)
            except SystemExit as exc:
                code = exc.code
            except BaseException as exc:  # noqa: BLE001 - a traceback (or a hang) is the failure
                bad.append((kind, i, cmd[0], type(exc).__name__, str(exc)[:80]))
                continue
            finally:
                signal.alarm(0)
                signal.signal(signal.SIGALRM, old)
            said = err.getvalue() + out.getvalue()  # an error, or (recover) what was kept and lost
            if code not in (0, 1, 2) or "Traceback" in said or (code and not said.strip()):
                bad.append((kind, i, cmd[0], code, said[-200:]))
    assert bad == []
