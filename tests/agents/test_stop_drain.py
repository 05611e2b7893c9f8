"""A stop that is not the cloud server's does not make an agent lose the server's own stop.

On the stop, an agent's loop (agents/serve.py) first takes the deep states the stop may have
overtaken, for up to STOP_DRAIN_S. It began that drain on anything put on the stop key, before
the stop was decoded, and dropped everything but deep states meanwhile: junk on ``ctl/stop``
right before the genuine stop made the agent discard the genuine one, refuse the junk, and run
on until its idle timeout (exit code 1, "timed out"). Now only a valid stop from the server
starts the drain. One agent, a real (unconnected peer) Zenoh session and its own subscription to
the stop key, in a fresh interpreter.
"""

from __future__ import annotations

import json
import subprocess
import sys

SCRIPT = r"""
import json, time
import zenoh
from deepteams.agents.agent import Agent, AgentOptions
from deepteams.agents.serve import Stop, _loop
from deepteams.common.runtime.bus import make_config
from deepteams.common.model.scenario import load
from deepteams.common.structures import structure_of
from deepteams.common.wire import CLOUD, Control, Params, encode

sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 10})
st = structure_of(sc)
opts = AgentOptions(scenario=sc, agent=1, run="drain", connect=[], idle_timeout=3.0, rejoin_after=60.0)
with zenoh.open(make_config("peer")) as session:
    a = Agent(opts, session)
    a.on_params(Params(CLOUD, 0, 1, 0, n=sc.n, epoch=0, public=tuple(st.public_of_members(st.members()))))
    stop = Stop()
    key = a.keys.ctl("stop")
    sub = stop.inbox.subscribe(session, key, "stop")
    session.put(key, b"\x93junk")  # anyone's bytes on the stop key (a run without --secure)
    session.put(key, encode(Control(CLOUD, 0, 1, time.time_ns(), reason="done")))
    code = _loop(session, opts, [a], stop)
    print(json.dumps({"code": code, "status": a.status, "dropped": a.dropped}))
    sub.undeclare()
"""


def test_junk_on_the_stop_key_does_not_hide_the_servers_stop() -> None:
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"code": 0, "status": "stopped: done", "dropped": 1}, got
