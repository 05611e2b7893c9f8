"""How many Zenoh client sessions one router accepts, and how fast: no control work at all.

    .venv/bin/python benchmarks/bench_sessions.py [--n 200] [--stagger-ms 0] [--raw]
        [--set transport/unicast/accept_pending=100 ...] [--client-set connect/timeout_ms=0 ...]

The parent imports zenoh and forks one router process, then n client processes (no session exists
before a fork). Every client opens one session in client mode (``make_config("client")``), says
over a pipe whether ``zenoh.open`` succeeded (and the error if not), then holds the session until
the parent has heard from all of them, so that all n sessions are open at the same time. The
router counts the clients it sees through a liveliness subscriber. Printed as one JSON line:
connected / failed, the time from the first fork until every client has answered, the errors,
the connected clients' memory (PSS from /proc/<pid>/smaps_rollup) and threads while every
session is open, and the router's PSS, threads, file descriptors and mappings.

``--raw`` builds the configs from the zenoh defaults (mode, endpoints, no scouting) instead of
``make_config``: what the project used before. ``--set`` / ``--client-set`` override one config
key (json5 value) on the router / on every client, to test one hypothesis at a time;
``--router-log`` / ``--client-log`` turn on zenoh's Rust log (the router's "No available SHM
counters" shows at debug level).

With ``--raw`` no more than about 352 clients connect, whatever n, however slowly they come
(``--stagger-ms``): zenoh's shared-memory extension leases 8 counters (one per priority) per
transport from a fixed table of 2810 in the router's SHM segment and refuses the handshake when
it is empty. ``make_config`` turns shared memory off, raises ``max_sessions`` (default 1000) and
``accept_pending``, and lets clients retry.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import select
import sys
import time

import zenoh

from deepteams.common.runtime.bus import free_endpoint, make_config


def _raw_config(mode: str, listen: list[str], connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def _config(mode: str, raw: bool, listen: list[str], connect: list[str],
            overrides: list[str]) -> zenoh.Config:
    conf = (_raw_config(mode, listen, connect) if raw
            else make_config(mode, listen=listen, connect=connect))
    for item in overrides:
        key, _, value = item.partition("=")
        conf.insert_json5(key, value)
    return conf


def pss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def threads(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return None


def _count(folder: str) -> int | None:
    try:
        return len(os.listdir(folder))
    except OSError:
        return None


def _lines(path: str) -> int | None:
    try:
        with open(path) as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def _router(endpoint: str, args, ready_w: int, count_w: int, quit_r: int) -> None:
    seen: set[str] = set()
    if args.router_log:
        zenoh.init_log_from_env_or(args.router_log)
    with zenoh.open(_config("router", args.raw, [endpoint], [], args.set)) as s:
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(str(sample.key_expr))

        sub = s.liveliness().declare_subscriber("bench/alive/*", on_token)
        os.write(ready_w, b"R")
        select.select([quit_r], [], [])  # the parent closes its end when it is done
        os.write(count_w, json.dumps(len(seen)).encode())
        del sub


def _client(i: int, endpoint: str, args, report_w: int, release_r: int) -> int:
    t0 = time.monotonic()
    if args.client_log:
        level, _, folder = args.client_log.partition(":")
        fd = os.open(os.path.join(folder or ".", f"client-{i}.log"),
                     os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        zenoh.init_log_from_env_or(level)
    try:
        conf = _config("client", args.raw, [], [endpoint], args.client_set)
        with zenoh.open(conf) as s:
            token = s.liveliness().declare_token(f"bench/alive/{i}")
            msg = f"C {time.monotonic() - t0:.3f} {os.getpid()}\n"
            os.write(report_w, msg.encode())
            select.select([release_r], [], [])  # EOF once the parent has every answer
            del token
        return 0
    except Exception as exc:  # noqa: BLE001 - the error text is the measurement
        msg = f"F {time.monotonic() - t0:.3f} {type(exc).__name__}: {exc}".replace("\n", " ")
        os.write(report_w, (msg[:400] + "\n").encode())
        return 1


def run(args) -> dict:
    endpoint = free_endpoint()
    ready_r, ready_w = os.pipe()
    count_r, count_w = os.pipe()
    quit_r, quit_w = os.pipe()
    router = os.fork()
    if router == 0:
        code = 0
        try:
            for fd in (ready_r, count_r, quit_w):
                os.close(fd)
            _router(endpoint, args, ready_w, count_w, quit_r)
        except BaseException:  # noqa: BLE001
            code = 1
        os._exit(code)
    for fd in (ready_w, count_w, quit_r):
        os.close(fd)
    if os.read(ready_r, 1) != b"R":
        raise SystemExit("router did not start")

    report_r, report_w = os.pipe()
    release_r, release_w = os.pipe()
    kids: list[int] = []
    cpu_s: list[float] = []
    router_cpu: list[float] = []
    t0 = time.monotonic()
    try:
        for i in range(args.n):
            pid = os.fork()
            if pid == 0:
                code = 1
                try:
                    for fd in (report_r, release_w, ready_r, count_r, quit_w):
                        os.close(fd)
                    code = _client(i, endpoint, args, report_w, release_r)
                finally:
                    os._exit(code)
            kids.append(pid)
            if args.stagger_ms:
                time.sleep(args.stagger_ms / 1000)
        t_forked = time.monotonic() - t0
        os.close(report_w)
        buf = b""
        lines: list[str] = []
        deadline = time.monotonic() + args.timeout
        with os.fdopen(report_r, "rb", buffering=0) as rf:
            while len(lines) < args.n and time.monotonic() < deadline:
                ready, _, _ = select.select([rf], [], [], 1.0)
                if not ready:
                    continue
                chunk = rf.read(65536)
                if not chunk:
                    break
                buf += chunk
                *done, buf = buf.split(b"\n")
                lines += [d.decode() for d in done]
        t_all = time.monotonic() - t0
        ok = [ln for ln in lines if ln.startswith("C")]
        bad = [ln for ln in lines if ln.startswith("F")]
        # Memory while every connected client holds its session open (until released).
        alive = [int(ln.split()[2]) for ln in ok]
        pss = [v for v in (pss_kib(p) for p in alive) if v is not None]
        rss = [v for v in (rss_kib(p) for p in alive) if v is not None]
        thr = [v for v in (threads(p) for p in alive) if v is not None]
        router_pss = pss_kib(router)
        router_threads = threads(router)
        router_fds = _count(f"/proc/{router}/fd")
        dev_shm = _count("/dev/shm")
        router_maps = _lines(f"/proc/{router}/maps")
        os.close(quit_w)
        quit_w = -1
        seen = json.loads(os.read(count_r, 100) or b"null")
    finally:
        os.close(release_w)
        if quit_w != -1:
            os.close(quit_w)
        for pid in kids:
            _, _, ru = os.wait4(pid, 0)
            cpu_s.append(ru.ru_utime + ru.ru_stime)
        _, _, ru = os.wait4(router, 0)
        router_cpu.append(ru.ru_utime + ru.ru_stime)
    errors = collections.Counter(" ".join(ln.split()[2:]) for ln in bad)
    open_times = sorted(float(ln.split()[1]) for ln in ok)
    return {
        "n": args.n, "connected": len(ok), "failed": len(bad), "silent": args.n - len(lines),
        "router_saw": seen, "fork_s": round(t_forked, 2), "all_answered_s": round(t_all, 2),
        "open_s_median": open_times[len(open_times) // 2] if open_times else None,
        "open_s_max": open_times[-1] if open_times else None,
        "fail_s_max": max((float(ln.split()[1]) for ln in bad), default=None),
        "errors": dict(errors.most_common(5)),
        "client_pss_kib_mean": round(sum(pss) / len(pss)) if pss else None,
        "client_rss_kib_mean": round(sum(rss) / len(rss)) if rss else None,
        "clients_pss_mib_total": round(sum(pss) / 1024) if pss else None,
        "client_cpu_ms_mean": round(1000 * sum(cpu_s) / len(cpu_s), 1) if cpu_s else None,
        "client_threads_mean": round(sum(thr) / len(thr), 1) if thr else None,
        "router_cpu_s": round(router_cpu[0], 2) if router_cpu else None,
        "router_pss_kib": router_pss, "router_threads": router_threads,
        "router_fds": router_fds, "dev_shm_entries": dev_shm,
        "router_maps": router_maps,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=200, help="client processes (default 200)")
    ap.add_argument("--stagger-ms", type=float, default=0.0, help="pause between forks")
    ap.add_argument("--timeout", type=float, default=180.0, help="give up waiting after (s)")
    ap.add_argument("--raw", action="store_true", help="zenoh defaults instead of make_config")
    ap.add_argument("--router-log", default="", metavar="LEVEL",
                    help="the router's Rust log level (to stderr), e.g. warn or debug")
    ap.add_argument("--client-log", default="", metavar="LEVEL:DIR",
                    help="each client's Rust log into DIR/client-<i>.log")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON5",
                    help="override a router config key")
    ap.add_argument("--client-set", action="append", default=[], metavar="KEY=JSON5",
                    help="override a client config key")
    args = ap.parse_args()
    res = run(args)
    print(json.dumps(res), flush=True)
    sys.exit(0 if res["connected"] == args.n else 1)


if __name__ == "__main__":
    main()
