"""make_config: shared memory off, a router takes more than 351 clients, clients retry their router.

The sessions live in child interpreters (this process never opens one, so a later fork in the
same test run cannot inherit a Zenoh runtime). Every wait is bounded and waits on something the
test can see: a line on a pipe, a TCP connection on a socket, a process exit.
"""

from __future__ import annotations

import json
import queue
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from deepteams.common.runtime.bus import CONNECT_TIMEOUT_MS, free_endpoint, make_config

pytestmark = pytest.mark.processes


def _get(conf, key: str):
    return json.loads(conf.get_json(key))


def test_config_values_for_every_mode() -> None:
    for mode in ("router", "peer", "client"):
        conf = make_config(mode, listen=[], connect=["tcp/127.0.0.1:7447"])
        assert _get(conf, "mode") == mode
        assert _get(conf, "transport/shared_memory/enabled") is False
        assert _get(conf, "scouting/multicast/enabled") is False
    client = make_config("client", connect=["tcp/127.0.0.1:7447"])
    assert _get(client, "connect/timeout_ms") == CONNECT_TIMEOUT_MS > 0
    assert _get(client, "connect/exit_on_failure") is True
    assert _get(client, "connect/retry")["period_max_ms"] <= 1000
    assert _get(make_config("client", connect=[], connect_timeout_ms=0), "connect/timeout_ms") == 0
    router = make_config("router", listen=["tcp/127.0.0.1:7447"])
    assert _get(router, "transport/unicast/max_sessions") > 1001  # 1000 agents and a recorder
    assert _get(router, "transport/unicast/accept_pending") >= 1000
    assert _get(router, "connect/timeout_ms") == 0
    assert _get(make_config("peer", connect=["tcp/127.0.0.1:7447"]), "connect/timeout_ms") == -1


MANY = r"""
import contextlib, sys, zenoh
from deepteams.common.runtime.bus import free_endpoint, make_config
n = int(sys.argv[1])
endpoint = free_endpoint()
ok = 0
with zenoh.open(make_config("router", listen=[endpoint])), contextlib.ExitStack() as stack:
    for _ in range(n):
        try:
            stack.enter_context(zenoh.open(make_config("client", connect=[endpoint],
                                                       connect_timeout_ms=0)))
            ok += 1
        except zenoh.ZError as exc:
            print("failed:", exc, file=sys.stderr)
            break
    print(ok, flush=True)
"""


def test_one_router_accepts_more_than_351_clients() -> None:
    # With zenoh's shared memory on, the router's table of 2810 SHM counters (8 per transport)
    # refused the 352nd client; one process holding all the client sessions shows it in ~1 s.
    n = 400
    proc = subprocess.run([sys.executable, "-c", MANY, str(n)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [str(n)], proc.stderr[-2000:]


CLIENT = r"""
import sys, zenoh
from deepteams.common.runtime.bus import make_config
with zenoh.open(make_config("client", connect=[sys.argv[1]])) as s:
    token = s.liveliness().declare_token("test/bus/client")
    print("open", flush=True)
    sys.stdin.read()  # until the test closes our stdin
"""

ROUTER = r"""
import queue, sys, zenoh
from deepteams.common.runtime.bus import make_config
seen = queue.SimpleQueue()
with zenoh.open(make_config("router", listen=[sys.argv[1]])) as s:
    sub = s.liveliness().declare_subscriber("test/bus/*", lambda smp: seen.put(str(smp.key_expr)),
                                            history=True)
    print("listening", flush=True)
    print("seen", seen.get(timeout=60), flush=True)
    sys.stdin.read()
"""


def _lines(proc: subprocess.Popen) -> queue.SimpleQueue:
    q: queue.SimpleQueue = queue.SimpleQueue()

    def pump() -> None:
        for line in proc.stdout:
            q.put(line.strip())
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _expect(q: queue.SimpleQueue, prefix: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while True:
        line = q.get(timeout=max(0.0, deadline - time.monotonic()))
        assert line is not None, f"the process ended before printing {prefix!r}"
        if line.startswith(prefix):
            return line


def _spawn(script: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", script, endpoint], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def _stop(*procs: subprocess.Popen | None) -> list[int | None]:
    codes: list[int | None] = []
    for p in procs:
        if p is None:
            codes.append(None)
            continue
        try:
            p.stdin.close()
            codes.append(p.wait(timeout=20))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes.append(None)
    return codes


def test_a_client_started_before_its_router_connects_once_the_router_listens() -> None:
    endpoint = free_endpoint()
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    # A bare TCP listener on the router's port: it sees the client's attempts and drops each
    # (RST, so no TIME_WAIT keeps the port from the router); two attempts prove a retry.
    stand_in = socket.create_server((host, int(port)))
    stand_in.settimeout(20)
    client = router = None
    try:
        client = _spawn(CLIENT, endpoint)
        out = _lines(client)
        for _ in range(2):
            conn, _ = stand_in.accept()
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()
        stand_in.close()
        assert client.poll() is None, "the client gave up instead of retrying"
        router = _spawn(ROUTER, endpoint)
        routed = _lines(router)
        _expect(routed, "listening", 20)
        _expect(out, "open", 20)
        assert _expect(routed, "seen", 20) == "seen test/bus/client"
    finally:
        stand_in.close()
        codes = _stop(client, router)
    assert codes == [0, 0]


GIVE_UP = r"""
import sys, zenoh
from deepteams.common.runtime.bus import make_config
try:
    zenoh.open(make_config("client", connect=[sys.argv[1]], connect_timeout_ms=int(sys.argv[2])))
except zenoh.ZError:
    sys.exit(0)
sys.exit(1)
"""


def _attempts_until_it_gives_up(timeout_ms: int) -> int:
    """How many TCP connections a client with ``connect_timeout_ms`` makes to a stand-in that
    resets each one (no router ever answers) before ``zenoh.open`` fails."""
    endpoint = free_endpoint()
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    stand_in = socket.create_server((host, int(port)))
    stand_in.settimeout(0.1)
    proc = subprocess.Popen([sys.executable, "-c", GIVE_UP, endpoint, str(timeout_ms)],
                            stderr=subprocess.PIPE, text=True)
    attempts = 0
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                conn, _ = stand_in.accept()
            except TimeoutError:
                continue
            attempts += 1
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()
        code = proc.wait(timeout=20)
    finally:
        stand_in.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 0, proc.stderr.read()[-2000:]  # it gave up with zenoh's error, not hung
    return attempts


def test_a_client_with_no_router_gives_up_after_its_timeout() -> None:
    # Retries every 50 ms at first (period_init_ms): within 400 ms it tries again; with a
    # timeout of 0 it tries once (zenoh's client default) and gives up.
    assert _attempts_until_it_gives_up(400) >= 2
    assert _attempts_until_it_gives_up(0) == 1
