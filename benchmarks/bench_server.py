"""The cloud server's own CPU per agent and step, without the agents' processes.

    .venv/bin/python benchmarks/bench_server.py [--n 100] [--steps 200] [--groups 0] [--repeat 3]

One process: a real Zenoh router session holds a real :class:`deepteams.broker.server.Broker`;
the agents' messages (genuine encoded Registers and States, or with ``--groups K`` one Batch per
group of K) are put on its inbox queue in arrival order (every registration, then each step's n
States) before it runs, so what is measured is the server's Python per message: decoding,
validation, bookkeeping, the aggregate and the broadcast (the Deep's put into the router, with no
subscriber). Zenoh's routing of the same messages between processes is not in it (it is the
router's, in every run: see bench_levels.py). Prints the CPU per agent and step of each repeat.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def feed(broker, sc, st, n: int, T: int, K: int) -> int:
    from deepteams.common.simulate import simulate
    from deepteams.common.wire import Batch, BatchRegister, Keys, Register, State, encode

    keys = Keys(broker.opts.run)
    ref = simulate(sc)
    q = broker.inbox.queue
    count = 0
    members = [st.member(i) for i in range(n)]
    if K <= 1:
        for i, mb in enumerate(members):
            q.put(("register", keys.register(i), encode(Register(
                i, -1, 1, time.time_ns(), alpha=mb.alpha, c=tuple(mb.c), gamma=mb.gamma, r=tuple(mb.r),
                pid=1, epoch=0))))
        for k in range(T):
            for i, mb in enumerate(members):
                x = ref.x[k, i]
                q.put(("state", keys.state(i), encode(State(
                    i, k, k + 1, time.time_ns(), x=tuple(x.tolist()),
                    contrib=tuple(st.contribution(mb, x).reshape(-1).tolist()),
                    u_prev=tuple((ref.u[k - 1, i] if k else np.zeros(sc.d_u)).tolist())))))
                count += 1
        return count
    for a in range(0, n, K):
        b = min(a + K, n) - 1
        mbs = members[a:b + 1]
        C = np.stack([m.c for m in mbs])
        q.put(("register_group", keys.group_register(a, b), encode(BatchRegister(
            a, -1, 1, time.time_ns(), count=b - a + 1, alpha=np.array([m.alpha for m in mbs]), c=C,
            gamma=np.array([m.gamma for m in mbs]), r=np.stack([m.r for m in mbs]), pid=1, epoch=0))))
    for k in range(T):
        for a in range(0, n, K):
            b = min(a + K, n) - 1
            C = np.stack([m.c for m in members[a:b + 1]])
            x = ref.x[k, a:b + 1]
            q.put(("batch", keys.batch(a, b), encode(Batch(
                a, k, k + 1, time.time_ns(), count=b - a + 1, x=x,
                u_prev=ref.u[k - 1, a:b + 1] if k else np.zeros((b - a + 1, sc.d_u)),
                partial=tuple(st.partial(C, x).reshape(-1).tolist())))))
            count += 1
    return count


def one(n: int, T: int, K: int) -> tuple[float, float]:
    from deepteams.broker.server import Broker, BrokerOptions
    from deepteams.common.model.scenario import load
    from deepteams.common.runtime.bus import free_endpoint, make_config, open_session
    from deepteams.common.structures import structure_of

    sc = load("example1-constrained", overrides={"team.n": n, "team.T": T})
    st = structure_of(sc)
    opts = BrokerOptions(scenario=sc, run="bench", listen=[free_endpoint()], structure=st,
                         groups=[(a, min(a + K, n) - 1) for a in range(0, n, K)] if K > 1 else [])
    with open_session(make_config("router", listen=opts.listen), "bench server") as session:
        broker = Broker(opts, session)
        messages = feed(broker, sc, st, n, T, K)
        cpu0, t0 = time.process_time(), time.perf_counter()
        broker.register_all()
        broker.run_steps()
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - t0
        steps_per_s = T / wall
        for sub in broker.subs:
            sub.undeclare()
    assert broker.stragglers == 0 and broker.dropped == 0, (broker.stragglers, broker.drop_reasons)
    return cpu * 1e6 / (n * T), cpu * 1e6 / messages, steps_per_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--groups", type=int, default=0, help="K > 1: one Batch per group of K agents")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    for r in range(args.repeat):
        per_agent, per_msg, rate = one(args.n, args.steps, args.groups)
        how = f"groups of {args.groups}" if args.groups > 1 else "one State per agent"
        print(f"n={args.n} T={args.steps} {how} (repeat {r}): server CPU {per_agent:.1f} us per agent step, "
              f"{per_msg:.1f} us per message ({rate:.0f} steps/s with every message waiting)")


if __name__ == "__main__":
    main()
