"""A lying group against a real cloud server (tests/security/test_group_acl.py).

    python hostile_group.py OUT_DIR CHECK [HOW]

Forks the server (``check_partials`` = CHECK), then as group 0-3 of a 4-agent run registers
its true loadings and, on the Params, reports step 0 with a partial ten times the sum of its
agents' true initial states, and as its rows (HOW) those states ("tenfold", the default) or
states near the largest float ("overflow": finite numbers whose sum is not, so that a check to
a tolerance scaled by the rows' size admits any partial). Prints one JSON line: the deep states
broadcast (step, X), the partial a liar would have made the team act on, and the server's drop
reasons.
"""

from __future__ import annotations

import json
import os
import select
import sys
import time
from pathlib import Path

import numpy as np


def main(out: Path, check: bool, how: str = "tenfold") -> int:
    from deepteams.broker.server import BrokerOptions, serve
    from deepteams.common.model.scenario import load
    from deepteams.common.runtime.bus import free_endpoint, make_config, open_session
    from deepteams.common.runtime.journal import read_journal
    from deepteams.common.runtime.rundir import RunDir
    from deepteams.common.structures import structure_of
    from deepteams.common.wire import Batch, BatchRegister, Deep, Keys, decode, encode, rows

    sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 3})
    st = structure_of(sc)
    run, endpoint = "lie1", free_endpoint()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the cloud server; the step-0 wait ends after 3 s without a valid batch
        os.close(r)
        code = 1
        try:
            code = serve(BrokerOptions(scenario=sc, run=run, listen=[endpoint], out=out, progress_fd=w,
                                       structure=st, step_timeout=1.0, register_timeout=3.0,
                                       check_partials=check, report_wait=0.5))
        finally:
            os._exit(code)
    os.close(w)
    ready, _, _ = select.select([r], [], [], 30)
    assert ready and os.read(r, 1) == b"R", "the server did not start"
    keys = Keys(run)
    members = [st.member(i) for i in range(4)]
    C = np.stack([m.c for m in members])
    x0 = np.stack([sc.x0[i] for i in range(4)])
    lie = 10.0 * st.partial(C, x0)
    if how == "tenfold":
        shown = x0
    elif how == "cancel":  # finite rows whose contributions cancel (c_0 == c_1): +-1e300
        assert C[0, 0] == C[1, 0], C
        shown = x0.copy()
        shown[0], shown[1] = 1e300, -1e300
    else:
        shown = np.full_like(x0, np.finfo(float).max / 2)
    deeps = []
    got: list[tuple[str, bytes]] = []
    with open_session(make_config("client", connect=[endpoint]), "liar") as session:
        subs = [session.declare_subscriber(k, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
                for k in (keys.params, keys.deep)]
        reg = BatchRegister(0, -1, 1, time.time_ns(), count=4, alpha=np.array([m.alpha for m in members]),
                            c=C, gamma=np.array([m.gamma for m in members]),
                            r=np.stack([m.r for m in members]), pid=os.getpid(), epoch=0)
        sent = False
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not os.waitpid(pid, os.WNOHANG)[0]:
            if not sent and not any(k == keys.params for k, _ in got):
                session.put(keys.group_register(0, 3), encode(reg))  # until the Params come
            elif not sent:
                session.put(keys.batch(0, 3), encode(Batch(0, 0, 1, time.time_ns(), count=4, x=shown,
                                                           u_prev=np.zeros((4, sc.d_u)),
                                                           partial=tuple(lie.reshape(-1)))))
                sent = True
            for k, body in list(got):
                if k == keys.deep:
                    d = decode(body, st.shapes, expect=Deep)
                    if all(e["step"] != d.step for e in deeps):
                        deeps.append({"step": d.step, "X": float(rows(d.X, st.m, sc.d_x, "X")[0, 0] * 4)})
            if deeps:
                break
            time.sleep(0.05)
        for s in subs:
            s.undeclare()
    os.kill(pid, 15)
    os.waitpid(pid, 0)
    report = read_journal(RunDir(out).server).fact_json("report") or {}
    reasons = list(report.get("drop_reasons", {}))
    print(json.dumps({"deeps": deeps, "lie": float(lie[0, 0]), "drop_reasons": reasons}))
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), json.loads(sys.argv[2]), *sys.argv[3:4]))
