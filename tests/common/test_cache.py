"""A group's process cache answers the recorder's history query like per-key advanced caches do.

Real Zenoh sessions (a router and two clients) in a child interpreter, so this process never
opens one; the recorder's own query (history_selector, as broker/recording/loop.py sends it).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.processes

SCRIPT = r"""
import json, sys, threading, zenoh
from deepteams.broker.recording.loop import history_selector
from deepteams.common.runtime.bus import Outbox, free_endpoint, make_config
from deepteams.common.runtime.cache import CACHED, ProcessCache
from deepteams.common.wire import State, decode

ep = free_endpoint()
root = "deepteams/c1"
keys = [f"{root}/agent/{i}/state" for i in (3, 4)]
live = []
with zenoh.open(make_config("router", listen=[ep])) as router, \
        zenoh.open(make_config("client", connect=[ep])) as pub, \
        zenoh.open(make_config("client", connect=[ep])) as rec:
    got_live = threading.Event()

    def on_sample(s):
        att = s.attachment
        marked = att is not None and att.to_bytes() == CACHED
        live.append([str(s.key_expr), decode(s.payload.to_bytes()).seq, marked])
        if len(live) == 10:
            got_live.set()

    sub = rec.declare_subscriber(f"{root}/**", on_sample)
    for _ in rec.liveliness().get(f"{root}/**", timeout=2.0):  # the router has the subscriber
        pass
    cache = ProcessCache(pub, root, 4)
    outs = [Outbox(pub, i, shared=cache) for i in (3, 4)]
    for k in range(5):
        for out, key in zip(outs, keys):
            out.put(key, State(out.sender, k, out.next_seq(key), 1, x=(1.0, 2.0)))
    assert got_live.wait(10.0), live
    replies = [[str(r.ok.key_expr), decode(r.ok.payload.to_bytes()).seq, r.ok.attachment.to_bytes() == CACHED]
               for r in rec.get(history_selector(root, 3), target=zenoh.QueryTarget.ALL,
                                consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0)
               if r.ok is not None]
    whole = [r.ok is not None for r in rec.get(history_selector(root, 99), target=zenoh.QueryTarget.ALL,
                                               consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0)]
    pubs = [p for o in outs for p in o._publishers.values()]
    print(json.dumps({"live": live, "replies": replies, "whole": len(whole),
                      "advanced": sum(type(p).__name__ == "CachingPublisher" for p in pubs)}))
"""


def test_the_process_cache_serves_the_last_samples_of_each_key() -> None:
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    keys = [f"deepteams/c1/agent/{i}/state" for i in (3, 4)]
    # Live: every sample, marked as one that may come again (so the recorder drops its copy).
    assert sorted(map(tuple, res["live"])) == sorted((k, s, True) for k in keys for s in range(1, 6))
    # History, _max=3: the last 3 of each key, marked; the cache keeps 4, so 99 gives 4 each.
    assert sorted(map(tuple, res["replies"])) == sorted((k, s, True) for k in keys for s in (3, 4, 5))
    assert res["whole"] == 8
    assert res["advanced"] == 0  # plain publishers: no queryable per key
