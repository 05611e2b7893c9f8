"""A Zenoh session in its own process that serves journals or fetches them (test_journal_service.py).

    python journal_node.py SPEC_JSON

SPEC: {"mode", "listen", "connect", "run", "certs" (or absent), "role", "acl" (a block or
absent)}. The session is opened here, in a fresh process, never before a fork. Commands on
stdin, one JSON object per line; after each, one line ``OK <json>`` (or ``FAIL <text>``);
``OPEN <zid>`` once the session is open:

- ``{"cmd": "serve", "path": P, "name": N or null}``: serve_journal -> ``{"key"}``
- ``{"cmd": "stats"}`` -> ``{name: [served, refused]}``
- ``{"cmd": "index"}`` -> ``{"names": [...]}``: the names answering the index query
- ``{"cmd": "fetch", "held": {key: [[seq, stamp]]}, "timeout": s, "out": FILE}``: fetch_journals,
  the result written to FILE as msgpack ``{name: {"records": [[kind, seq, key, body]],
  "complete", "error", "meta", "views"}}`` (``views``: what the RemoteJournal's methods say)
  -> ``{"names": [...]}``
- ``{"cmd": "raw", "selector": S, "payload": HEX or null, "timeout": s}``: one query ->
  ``{"ok": [envelope "t" of each ok reply], "err": [text of each error reply]}``
- ``{"cmd": "quit"}`` (or end of input).
"""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path


def main() -> int:
    spec = json.loads(sys.argv[1])
    import msgpack
    import zenoh

    from deepteams.common.runtime.bus import make_config
    from deepteams.common.runtime.journal_service import (
        fetch_journals,
        index_query,
        journals_selector,
        name_of,
        serve_journal,
    )
    from deepteams.common.wire import Keys

    lock = threading.Lock()

    def emit(line: str) -> None:
        with lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    keys = Keys(spec["run"])
    conf = make_config(spec["mode"], listen=spec.get("listen") or [], connect=spec.get("connect") or [],
                       connect_timeout_ms=10_000)
    if spec.get("certs"):
        from deepteams.common.security import apply_access_control, apply_tls

        apply_tls(conf, spec["certs"], spec["role"])
        if spec.get("acl"):
            apply_access_control(conf, spec["acl"])
    services = []
    with zenoh.open(conf) as session:
        emit(f"OPEN {session.info.zid()}")
        for line in sys.stdin:
            try:
                c = json.loads(line)
            except ValueError:
                break
            cmd = c.get("cmd")
            if cmd == "quit":
                break
            try:
                if cmd == "serve":
                    svc = serve_journal(session, keys, c.get("name"), c["path"])
                    services.append(svc)
                    emit("OK " + json.dumps({"key": svc.key}))
                elif cmd == "stats":
                    emit("OK " + json.dumps({s.name: [s.served, s.refused] for s in services}))
                elif cmd == "index":
                    names = []
                    for reply in session.get(journals_selector(keys), payload=index_query(),
                                             timeout=float(c.get("timeout", 2.0)),
                                             consolidation=zenoh.ConsolidationMode.NONE):
                        if reply.ok is not None:
                            names.append(name_of(keys, str(reply.ok.key_expr)))
                    emit("OK " + json.dumps({"names": sorted(n for n in names if n)}))
                elif cmd == "fetch":
                    held = {k: [tuple(x) for x in v] for k, v in c["held"].items()}
                    got = fetch_journals(session, keys, held, float(c.get("timeout", 5.0)),
                                         names=c.get("names"))
                    out = {name: {"records": [[r.kind, r.seq, r.key, r.body] for r in v.records],
                                  "complete": v.complete, "error": v.error, "meta": v.meta,
                                  "views": {"unconfirmed": sorted(v.unconfirmed()),
                                            "killed_last": v.killed_last(), "per_key": v.per_key(),
                                            "starts": v.starts(), "run": v.run(),
                                            "sent": [[r.key, r.seq, r.body] for r in v.sent()]}}
                           for name, v in got.items()}
                    Path(c["out"]).write_bytes(msgpack.packb(out, use_bin_type=True))
                    emit("OK " + json.dumps({"names": sorted(got)}))
                elif cmd == "raw":
                    payload = None if c.get("payload") is None else bytes.fromhex(c["payload"])
                    ok, err = [], []
                    for reply in session.get(c["selector"], payload=payload,
                                             timeout=float(c.get("timeout", 2.0)),
                                             consolidation=zenoh.ConsolidationMode.NONE):
                        if reply.ok is not None:
                            try:
                                env = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                                ok.append(env.get("t") if isinstance(env, dict) else None)
                            except Exception:  # noqa: BLE001 - reported as None
                                ok.append(None)
                        else:
                            err.append(reply.err.payload.to_bytes().decode(errors="replace"))
                    emit("OK " + json.dumps({"ok": ok, "err": err}))
                else:
                    emit(f"FAIL unknown command {cmd!r}")
            except Exception as exc:  # noqa: BLE001 - reported to the test, which decides
                emit(f"FAIL {type(exc).__name__}: {exc}".replace("\n", " "))
        for svc in reversed(services):
            svc.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
