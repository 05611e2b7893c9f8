"""A Zenoh session in its own process, driven line by line (a helper of test_mtls_acl.py).

    python zenoh_node.py SPEC_JSON

SPEC: {"mode", "listen", "connect", "certs" (or null), "role", "tls" (a raw
``transport/link/tls`` block, or null), "acl" (a block or null), "connect_timeout_ms"}.
The session is opened here, in a fresh process, never before a fork.

Commands on stdin, one per line: ``sub KEY``, ``put KEY TEXT`` (session put), ``pput KEY TEXT``
(through a declared publisher), ``bsub KEY`` (binary payloads), ``bput KEY HEX`` (bytes, through a
declared publisher), ``cput KEY TEXT`` (through deepteams' caching publisher, as the Outbox
does), ``hget SELECTOR`` (a query as the recorder's history makes), ``token KEY``, ``lsub KEY``,
``lget KEY``, ``quit``. Events on stdout:
``OPEN <zid>``, ``FAIL <error>``, ``OK <command>`` after each command, ``GOT KEY TEXT`` per
sample (``GOTB KEY HEX`` for ``bsub``), ``ALIVE KEY`` / ``GONE KEY`` per liveliness change,
``LREPLY KEY`` per token found, ``HREPLY KEY TEXT`` per reply to ``hget``.
"""

from __future__ import annotations

import json
import sys
import threading


def main() -> int:
    spec = json.loads(sys.argv[1])
    import zenoh

    from deepteams.common.runtime.bus import CachingPublisher, make_config
    from deepteams.common.security import apply_access_control, apply_tls

    lock = threading.Lock()

    def emit(line: str) -> None:
        with lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    conf = make_config(spec["mode"], listen=spec.get("listen") or [], connect=spec.get("connect") or [])
    if spec.get("connect_timeout_ms") is not None:
        conf.insert_json5("connect/timeout_ms", str(int(spec["connect_timeout_ms"])))
    if spec.get("certs"):
        apply_tls(conf, spec["certs"], spec["role"])
    if spec.get("tls") is not None:  # a raw block: e.g. a client that trusts the CA but has no certificate
        conf.insert_json5("transport/link/tls", json.dumps(spec["tls"]))
    if spec.get("acl"):
        apply_access_control(conf, spec["acl"])
    try:
        session_cm = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001 - reported to the test, which decides
        emit(f"FAIL {type(exc).__name__}: {exc}".replace("\n", " "))
        return 1
    keep: list = []
    publishers: dict = {}
    with session_cm as session:
        emit(f"OPEN {session.info.zid()}")

        def on_sample(sample) -> None:
            emit(f"GOT {sample.key_expr} {sample.payload.to_string()}")

        def on_bytes(sample) -> None:
            emit(f"GOTB {sample.key_expr} {sample.payload.to_bytes().hex()}")

        def on_token(sample) -> None:
            emit(f"{'ALIVE' if sample.kind == zenoh.SampleKind.PUT else 'GONE'} {sample.key_expr}")

        for line in sys.stdin:
            cmd, _, rest = line.strip().partition(" ")
            if cmd == "quit" or not cmd:
                break
            if cmd == "sub":
                keep.append(session.declare_subscriber(rest, on_sample))
            elif cmd == "bsub":
                keep.append(session.declare_subscriber(rest, on_bytes))
            elif cmd == "bput":
                key, _, hexed = rest.partition(" ")
                if key not in publishers:
                    publishers[key] = session.declare_publisher(key)
                    keep.append(publishers[key])
                publishers[key].put(bytes.fromhex(hexed))
            elif cmd == "put":
                key, _, text = rest.partition(" ")
                session.put(key, text)
            elif cmd == "pput":  # through a declared publisher, as deepteams' Outbox does
                key, _, text = rest.partition(" ")
                if key not in publishers:
                    publishers[key] = session.declare_publisher(key)
                    keep.append(publishers[key])
                publishers[key].put(text)
            elif cmd == "cput":  # a caching publisher: a queryable on KEY/@adv/pub/...
                key, _, text = rest.partition(" ")
                if key not in publishers:
                    publishers[key] = CachingPublisher(session, key, 16)
                    keep.append(publishers[key])
                publishers[key].put(text.encode())
            elif cmd == "hget":  # the recorder's history query (its parameters included)
                for reply in session.get(rest, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE):
                    if reply.ok is not None:
                        emit(f"HREPLY {reply.ok.key_expr} {reply.ok.payload.to_string()}")
            elif cmd == "token":
                keep.append(session.liveliness().declare_token(rest))
            elif cmd == "lget":  # a liveliness query, as the recorder makes at start
                for reply in session.liveliness().get(rest, timeout=3.0):  # acked within STEP_S
                    if reply.ok is not None:
                        emit(f"LREPLY {reply.ok.key_expr}")
            elif cmd == "lsub":
                keep.append(session.liveliness().declare_subscriber(rest, on_token, history=True))
            else:
                emit(f"FAIL unknown command {cmd!r}")
                continue
            emit(f"OK {cmd} {rest}")
        for entity in reversed(keep):
            entity.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
