"""A hostile probe of the cloud server: what one agent can put on its own keys must not kill
the server, stall the run or change what it broadcasts beyond that agent's own share.

A real Broker on a real Zenoh router session, fed genuine messages (the in-process simulator's
states) on its inbox as its subscriptions would, in a fresh interpreter per case (Zenoh sessions
stay out of pytest's process). Each case was first shown to do harm on the code before."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate

# Processes of their own (Zenoh routers, floods): not beside the runs of many processes.
pytestmark = pytest.mark.processes

HARNESS = r"""
import json, sys, tempfile, time
from pathlib import Path
import numpy as np
from deepteams.broker.server import Broker, BrokerOptions
from deepteams.common.errors import RunError
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint, make_config, open_session
from deepteams.common.simulate import simulate
from deepteams.common.structures import structure_of
from deepteams.common.wire import Deep, Keys, Register, State, encode

case = json.loads(sys.argv[1])
sc = load("example1-constrained", overrides={"team.n": 4, "team.T": case.get("T", 4)})
st = structure_of(sc)
ref = simulate(sc)
keys = Keys("probe")
opts = BrokerOptions(scenario=sc, run="probe", listen=[free_endpoint()], structure=st,
                     step_timeout=case.get("step_timeout", 0.5), register_timeout=2.0,
                     period=case.get("period", 0.0), out=Path(tempfile.mkdtemp()))
members = [st.member(i) for i in range(sc.n)]
sent = []
out = {}
with open_session(make_config("router", listen=opts.listen), "probe") as session:
    b = Broker(opts, session)
    put = b.out.put
    b.out.put = lambda key, msg: (sent.append(msg), put(key, msg))[1]
    q = lambda tag, key, payload: b.inbox.queue.put((tag, key, payload))

    def negative(seq):  # agent 3's own key: a State of step -1
        x = ref.x[0, 3]
        c = st.contribution(members[3], x).reshape(-1)
        q("state", keys.state(3), encode(State(3, -1, seq, time.time_ns(), x=tuple(x.tolist()),
                                               contrib=tuple(c.tolist()), u_prev=(0.0, 0.0))))

    if case.get("negative"):
        negative(90)  # before the registrations are in: held by register_all
    for i in range(sc.n):
        mb = members[i]
        f = dict(alpha=mb.alpha, c=tuple(mb.c), gamma=mb.gamma, r=tuple(mb.r), pid=1, epoch=0)
        step = -1
        if i == 3:
            f.update({k: tuple(v) if isinstance(v, list) else v for k, v in case.get("register", {}).items()})
            step = case.get("register_step", -1)
        q("register", keys.register(i), encode(Register(i, step, 1, time.time_ns(), **f)))
    if case.get("negative"):
        negative(91)  # after them: late at step 0
    for j in range(case.get("future", 0)):  # agent 3's own key: states for steps past the run
        x = ref.x[0, 3]
        c = st.contribution(members[3], x).reshape(-1)
        q("state", keys.state(3), encode(State(3, sc.T + j, 100 + j, time.time_ns(), x=tuple(x.tolist()),
                                               contrib=tuple(c.tolist()), u_prev=(0.0, 0.0))))
    for k in range(sc.T):
        for i in range(sc.n):
            if i == 3 and k == case.get("skip_at", -1):
                continue
            x = ref.x[k, i]
            if i == 3 and k == case.get("huge_at", -1):
                x = np.full(sc.d_x, case["huge"])
            c = st.contribution(members[i], x).reshape(-1)
            if i == 3 and k == case.get("lie_at", -1):
                c = c * case["lie"]  # its true state, a contribution that is not c_3 x_3'
            u = ref.u[k - 1, i] if k else np.zeros(sc.d_u)
            q("state", keys.state(i), encode(State(i, k, k + 1, time.time_ns(), x=tuple(x.tolist()),
                                                   contrib=tuple(c.tolist()), u_prev=tuple(u.tolist()))))
    try:
        b.register_all()
        b.run_steps()
        out["status"] = "finished"
    except RunError as exc:
        out["status"] = "failed: " + str(exc)
    except Exception as exc:  # what would end the server's process: serve() catches RunError only
        out["status"] = "raised " + type(exc).__name__
    out["deeps"] = [[d.step, len(d.glob)] for d in sent if isinstance(d, Deep)]
    out["X"] = [list(d.X) for d in sent if isinstance(d, Deep)]
    out["drop_reasons"] = b.drop_reasons
    out["global_failures"] = b.global_failures if hasattr(b, "global_failures") else None
    out["events"] = [e["kind"] for e in b.events]
    out["texts"] = [e["text"] for e in b.events]
    out["held"] = len(b.held)
    for s in b.subs:
        s.undeclare()
print(json.dumps(out))
"""


def _serve(case: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", HARNESS, json.dumps(case)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_the_genuine_run_broadcasts_every_step_with_its_global_solution() -> None:
    got = _serve({})
    assert got["status"] == "finished" and got["global_failures"] == 0
    assert [s for s, _ in got["deeps"]] == [0, 1, 2, 3] and all(g for _, g in got["deeps"][:-1])


def test_a_state_of_huge_finite_numbers_does_not_kill_the_server() -> None:
    """Agent 3's own State of step 1 at 1e20 (its contribution consistent): the global problem
    of that aggregate fails in piqp (PIQP_MAX_ITER_REACHED), which escaped the server's loop and
    ended its process after the deep state of step 0. Now that step's deep state goes out without
    a global solution (the agents solve or fail alone), and the run goes on."""
    got = _serve({"huge_at": 1, "huge": 1e20})
    assert got["status"] == "finished", got
    assert [s for s, _ in got["deeps"]] == [0, 1, 2, 3]
    assert got["global_failures"] >= 1 and "global_failed" in got["events"]


@pytest.mark.parametrize("register", [{"c": [1e200]}, {"gamma": 1e-320}], ids=["loadings", "gamma"])
def test_a_registration_that_overflows_the_public_parameters_is_refused(register: dict) -> None:
    """Loadings of 1e200 raised ZeroDivisionError in the public parameters (the process ended);
    gamma = 1e-320 made them infinite, which every agent refuses. Now the registration is
    dropped and named; the agent counts as not registered (here: the registration times out)."""
    got = _serve({"register": register})
    assert got["status"].startswith("failed: registration timed out"), got
    assert "[3]" in got["status"] and got["drop_reasons"] == {"agent 3": 1}, got


def test_references_no_global_problem_takes_leave_the_run_without_global_solutions() -> None:
    """r = 1e30: the public parameters are finite but each step's global problem fails."""
    got = _serve({"register": {"r": [1e30, 1e30]}})
    assert got["status"] == "finished", got
    assert [s for s, _ in got["deeps"]] == [0, 1, 2, 3]


def test_a_registration_step_does_not_move_a_fresh_run_forward() -> None:
    """A fresh run registers at step -1; a restarted server resumes at the earliest step its
    agents register with. Agent 3 registering with step 3 in a fresh run made the server start
    at step 3 (steps 0-2 never broadcast, a 'resumed' event); with step 10**6 no step at all,
    and the run said finished. A server now resumes no later than its predecessors' broadcasts
    (its journal: none in a fresh run)."""
    for step in (3, 10**6):
        got = _serve({"register_step": step})
        assert got["status"] == "finished", got
        assert [s for s, _ in got["deeps"]] == [0, 1, 2, 3] and "resumed" not in got["events"], got


RESTART = r"""
import json, sys, tempfile, time
from pathlib import Path
import numpy as np
from deepteams.broker.server import Broker, BrokerOptions
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint, make_config, open_session
from deepteams.common.simulate import simulate
from deepteams.common.structures import structure_of
from deepteams.common.wire import Batch, BatchRegister, Deep, Keys, Register, State, encode

T, K0 = 22, 20
case = json.loads(sys.argv[1])
sc = load("example1-constrained", overrides={"team.n": 2, "team.T": T})
st = structure_of(sc)
ref = simulate(sc)
keys = Keys("probe")
out = Path(tempfile.mkdtemp())
members = [st.member(i) for i in range(sc.n)]


def serve(first: int, period: float, straggler: int | None = None) -> dict:
    opts = BrokerOptions(scenario=sc, run="probe", listen=[free_endpoint()], structure=st,
                         step_timeout=case.get("step_timeout", 2.0), register_timeout=5.0, period=period,
                         out=out)
    with open_session(make_config("router", listen=opts.listen), "probe") as session:
        b = Broker(opts, session)
        sent = []
        put = b.out.put
        b.out.put = lambda key, msg: (sent.append((time.monotonic(), msg)), put(key, msg))[1]
        regs = [("register", keys.register(i), encode(Register(
            i, first, 1, time.time_ns(), alpha=mb.alpha, c=tuple(mb.c), gamma=mb.gamma, r=tuple(mb.r),
            pid=2 if first >= 0 else 1, epoch=0))) for i, mb in enumerate(members)]
        states = []
        if case.get("group"):  # agents 0-1 as one batched group; the straggler: the group
            regs = [("register_group", keys.group_register(0, 1), encode(BatchRegister(
                0, first, 1, time.time_ns(), count=2, alpha=np.array([mb.alpha for mb in members]),
                c=np.stack([mb.c for mb in members]), gamma=np.array([mb.gamma for mb in members]),
                r=np.stack([mb.r for mb in members]), pid=2 if first >= 0 else 1, epoch=0)))]
            for k in range(max(first - 1 if straggler is not None else first, 0), T):
                if straggler is not None and k == first:
                    continue
                partial = sum(st.contribution(mb, ref.x[k, i]) for i, mb in enumerate(members))
                u = ref.u[k - 1] if k else np.zeros((2, sc.d_u))
                states.append(("batch", keys.batch(0, 1), encode(Batch(
                    0, k, k + 1, time.time_ns(), count=2, x=ref.x[k], u_prev=u,
                    partial=tuple(np.asarray(partial).reshape(-1).tolist())))))
        singles = range(max(first - 1 if straggler is not None else first, 0), T)
        for k in singles if not case.get("group") else ():
            for i, mb in enumerate(members):
                if (k == first - 1) != (i == straggler) or (i == straggler and k == first):
                    continue  # the straggler: its last state repeated, none of step `first`
                x = ref.x[k, i]
                u = ref.u[k - 1, i] if k else np.zeros(sc.d_u)
                states.append(("state", keys.state(i), encode(State(
                    i, k, k + 1, time.time_ns(), x=tuple(x.tolist()),
                    contrib=tuple(st.contribution(mb, x).reshape(-1).tolist()), u_prev=tuple(u.tolist())))))
        # "held": the straggler's repeated State comes before the registrations are all in
        # (held by register_all), else after them (late in run_steps)
        early = states[:1] if case.get("held") and straggler is not None else []
        for item in early + regs + states[len(early):]:
            b.inbox.queue.put(item)
        b.register_all()
        t0 = time.monotonic()
        b.run_steps()
        deeps = [(t - t0, m.step) for t, m in sent if isinstance(m, Deep)]
        for s in b.subs:
            s.undeclare()
    return {"k0": b.k0, "first_deep_after_s": deeps[0][0], "steps": [k for _, k in deeps],
            "X": [list(m.X) for _, m in sent if isinstance(m, Deep)]}


serve(-1, 0.0)  # the run so far: every step broadcast (journaled)
# a restarted server, its agents at step K0
print(json.dumps(serve(K0, case.get("period", 0.0), case.get("straggler"))))
"""


def _restart(case: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", RESTART, json.dumps(case)], capture_output=True, text=True,
                       timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_restarted_server_paces_from_where_it_resumes() -> None:
    """--period P counted from step 0: a server resuming at step 20 first slept 20 P (10 s at
    P = 0.5) before any broadcast, reading nothing meanwhile; it paces from its first step now."""
    got = _restart({"period": 0.5})
    assert got["k0"] == 20 and got["steps"] == [20, 21], got
    assert got["first_deep_after_s"] < 5.0, got  # 10 s before; here at once (a tenth of that)


@pytest.mark.parametrize("held", [False, True])
def test_a_restarted_servers_straggler_counts_with_its_last_state_not_zeros(held: bool) -> None:
    """Agent 1 repeats its last State (step 19) to a server restarted at step 20, then misses
    step 20: "its last state is used", said the event, and zeros were summed (X[0] 0.673
    against 1.326), the State dropped unused whether it came before the registrations were all
    in (held) or after (late). Its state of step 19 counts now, as for a straggler of a server
    that never restarted."""
    got = _restart({"straggler": 1, "step_timeout": 0.5, "held": held})
    assert got["k0"] == 20 and got["steps"] == [20, 21], got
    alpha = load("example1-constrained", overrides={"team.n": 2}).alpha
    ref = simulate(load("example1-constrained", overrides={"team.n": 2, "team.T": 22}))
    want = (alpha[0] * ref.x[20, 0] + alpha[1] * ref.x[19, 1]) / 2
    np.testing.assert_allclose(got["X"][0], want, rtol=1e-12, atol=0)


@pytest.mark.parametrize("held", [False, True])
def test_a_restarted_servers_straggling_group_counts_with_its_last_batch_not_zeros(held: bool) -> None:
    """The same for a batched group (agents 0-1, one identity) that repeats its batch of step 19
    and misses step 20: zeros were summed for it (X of step 20 all 0)."""
    got = _restart({"straggler": 0, "group": True, "step_timeout": 0.5, "held": held})
    assert got["k0"] == 20 and got["steps"] == [20, 21], got
    alpha = load("example1-constrained", overrides={"team.n": 2}).alpha
    ref = simulate(load("example1-constrained", overrides={"team.n": 2, "team.T": 22}))
    np.testing.assert_allclose(got["X"][0], (alpha[0] * ref.x[19, 0] + alpha[1] * ref.x[19, 1]) / 2,
                               rtol=1e-12, atol=0)


def test_a_straggler_with_no_state_known_is_said_to_count_as_zero() -> None:
    """Agent 3 misses step 0 (or a restarted server's first step with nothing of it held): the
    event said "its last state is used" where none was known and zeros were summed. It says
    so now; at step 2 its state of step 1 stands in, as said. (Step 0 waits the registration
    timeout, 2 s here: the event said the step timeout's 0.5 s.)"""
    for step, said in ((0, "within 2 s; no earlier state of it is known here: it counts as zero"),
                       (2, "within 0.5 s; its last state is used")):
        got = _serve({"skip_at": step})
        assert got["status"] == "finished", got
        text = next(t for t in got["texts"] if t.startswith("agent 3 did not report"))
        assert text.endswith(said) and f"step {step} " in text, text


def test_a_state_of_a_negative_step_is_refused_not_the_servers_end() -> None:
    """A State of step -1 on an agent's own key, held during registration or late at step 0,
    reached the straggler's stand-in (8d0753b), whose phase lookup raised ValueError: the
    server's process ended without its summary. It is refused now (named), the run as genuine."""
    genuine = _serve({})
    got = _serve({"negative": True})
    assert got["status"] == "finished" and got["X"] == genuine["X"], got
    assert got["drop_reasons"] == {"state of a negative step": 2}, got


def test_states_for_steps_past_the_run_are_refused_not_held() -> None:
    """States ahead of the step being collected are held for it; for steps past the run they
    were held for ever (300000 of them: 294 MiB, each step scanning them all). Now they are
    refused (named), and at most two future steps per agent are held."""
    got = _serve({"future": 3000})
    assert got["status"] == "finished" and [s for s, _ in got["deeps"]] == [0, 1, 2, 3], got
    assert got["held"] == 0, got
    assert got["drop_reasons"] == {"state past the run's last step": 3000}, got


def test_a_contribution_that_is_not_the_agents_state_times_its_loadings_is_not_summed() -> None:
    """Agent 3 reports its true state and a contribution ten times c_3 x_3': the deep state
    broadcast was the lie's (X[0] 0.529 against 0.049), the recording (its true x) hid it. The
    server now sums c_i x_i' of the reported state (one product an entry: exact) and names it."""
    genuine = _serve({})
    got = _serve({"lie_at": 1, "lie": 10.0})
    assert got["status"] == "finished" and got["X"] == genuine["X"], (got["X"], genuine["X"])
    assert got["drop_reasons"] == {"contribution not c_i x_i' of its state": 1}, got
