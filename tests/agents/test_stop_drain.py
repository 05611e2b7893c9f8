"""What is not the cloud server's does not steer an agent's loop: a stop that is not its own does
not make the agent lose the server's stop, and junk on its keys is not "hearing" from it.

On the stop, an agent's loop (agents/serve.py) first takes the deep states the stop may have
overtaken, for up to STOP_DRAIN_S. It began that drain on anything put on the stop key, before
the stop was decoded, and dropped everything but deep states meanwhile: junk on ``ctl/stop``
right before the genuine stop made the agent discard the genuine one, refuse the junk, and run
on until its idle timeout (exit code 1, "timed out"). Now only a valid stop from the server
starts the drain. Likewise any message, even one every member refused, counted as the server
heard from: junk on the deep-state key every 50 ms kept an agent whose server had died from
rejoining and from ever reaching its idle timeout, for as long as the junk came. One agent, a
real (unconnected peer) Zenoh session and its own subscriptions, in a fresh interpreter.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# Processes of their own (Zenoh routers, floods): not beside the runs of many processes.
pytestmark = pytest.mark.processes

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


FLOOD = r"""
import json, threading, time
import zenoh
from deepteams.agents.agent import Agent, AgentOptions
from deepteams.agents.serve import Stop, _loop
from deepteams.common.runtime.bus import make_config
from deepteams.common.model.scenario import load
from deepteams.common.structures import structure_of
from deepteams.common.wire import CLOUD, Params

sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 10})
st = structure_of(sc)
opts = AgentOptions(scenario=sc, agent=1, run="flood", connect=[], idle_timeout=1.5, rejoin_after=60.0)
LIMIT = 200  # 10 s of junk at most
with zenoh.open(make_config("peer")) as session:
    a = Agent(opts, session)
    a.on_params(Params(CLOUD, 0, 1, 0, n=sc.n, epoch=0, public=tuple(st.public_of_members(st.members()))))
    stop = Stop()
    sub = stop.inbox.subscribe(session, a.keys.deep, "deep")
    done, sent = threading.Event(), [0]

    def junk():  # anyone's bytes on the server's deep-state key, until the agent gives up
        while not done.is_set() and sent[0] < LIMIT:
            session.put(a.keys.deep, b"\x93junk")
            sent[0] += 1
            done.wait(0.05)

    t = threading.Thread(target=junk)
    t.start()
    code = _loop(session, opts, [a], stop)
    done.set()
    t.join()
    print(json.dumps({"code": code, "status": a.status, "dropped": a.dropped, "sent": sent[0],
                      "limit": LIMIT}))
    sub.undeclare()
"""


def test_junk_on_the_deep_key_is_not_hearing_from_the_server() -> None:
    p = subprocess.run([sys.executable, "-c", FLOOD], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["code"] == 1 and got["status"] == "timed out", got
    # It gave up while the junk still came (before, only once the junk stopped), refusing each.
    assert 0 < got["dropped"] <= got["sent"] < got["limit"], got
