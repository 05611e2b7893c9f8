"""The recorder's derived state (broker/recording/channels.py, ``Derived``) takes a group's batch
as one contiguous slice of rows and single States as a list of ids: both must leave the same
trajectories, counts, trails and derived messages, whatever order the rows come in. The
reference is the simulator's trajectory the rows were cut from."""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.broker.recording.batches import BatchRows
from deepteams.broker.recording.channels import TRAILS_TOPIC, Derived, position
from deepteams.common.model.scenario import load
from deepteams.common.simulate import simulate
from deepteams.common.wire import CLOUD, Deep, State

N, T = 60, 4


@pytest.fixture(scope="module")
def run():
    sc = load("example1-constrained", overrides={"team.n": N, "team.T": T})
    return sc, simulate(sc)


def _deep(sc, sim, k: int) -> Deep:
    return Deep(CLOUD, k, k + 1, 1_000 + k, xbar=tuple(sim.xbar[k].tolist()), X=tuple(sim.xbar[k].tolist()),
                s=tuple(sc.s[k].tolist()), live=sc.n)


def _u_prev(sc, sim, k: int) -> np.ndarray:
    return sim.u[k - 1] if k else np.zeros((sc.n, sc.d_u))


def _by_states(sc, sim, order: np.ndarray) -> tuple[Derived, list]:
    d = Derived(sc, trail_period_s=0.0)
    out = []
    for k in range(T):
        out += d.on_deep(_deep(sc, sim, k))
        for i in order:
            out += d.on_state(State(int(i), k, k + 1, 1_000 + k, x=tuple(sim.x[k, i].tolist()),
                                    contrib=tuple(sim.x[k, i].tolist()),
                                    u_prev=tuple(_u_prev(sc, sim, k)[i].tolist()), slack=0.0,
                                    solve_ns=1000))
    return d, out + d.flush(final=True)


def _by_batches(sc, sim, groups: list[tuple[int, int]]) -> tuple[Derived, list]:
    d = Derived(sc, trail_period_s=0.0)
    out = []
    for k in range(T):
        out += d.on_deep(_deep(sc, sim, k))
        for a, b in groups:
            rows = BatchRows(k, a, sim.x[k, a:b], _u_prev(sc, sim, k)[a:b], np.zeros(sc.d_x))
            out += d.on_batch(rows, 0.0, 1000 * (b - a), 1_000 + k)
    return d, out + d.flush(final=True)


def _trails_of(d: Derived, sc, sim) -> None:
    """Every trailed agent's path is its own trajectory, step by step."""
    assert len(d.trailed) < sc.n  # a subset: ids and trail slots differ
    for i in d.trailed:
        assert sorted(d.paths[i]) == list(range(T)), i
        for k in range(T):
            assert np.array_equal(d.paths[i][k], position(sim.x[k, i])), (i, k)
    assert set(d.paths) == set(d.trailed)  # no path for an agent without a trail


def test_states_in_any_order_keep_each_trail_its_own(run) -> None:
    """States of untrailed agents with high ids before trailed ones (the order a busy router
    may deliver): each trailed agent's path holds its own positions, no other agent's."""
    sc, sim = run
    order = np.argsort(-np.arange(sc.n) % 7, kind="stable")[::-1]  # high ids and low ids mixed
    d, _ = _by_states(sc, sim, order)
    _trails_of(d, sc, sim)
    assert np.array_equal(d.x, sim.x) and d._have_x.all() and (d._nx == sc.n).all()


@pytest.mark.parametrize("groups", [[(0, 60)], [(0, 25), (25, 50), (50, 60)], [(50, 60), (0, 25), (25, 50)]])
def test_batches_leave_what_the_states_leave(run, groups) -> None:
    sc, sim = run
    ds, out_s = _by_states(sc, sim, np.arange(sc.n))
    db, out_b = _by_batches(sc, sim, groups)
    _trails_of(db, sc, sim)
    assert np.array_equal(db.x, sim.x) and np.array_equal(db.x, ds.x)
    assert np.array_equal(np.nan_to_num(db.u, nan=7.0), np.nan_to_num(ds.u, nan=7.0))
    assert np.array_equal(db._nx, ds._nx) and np.array_equal(db._nu, ds._nu)
    assert np.array_equal(db._have_x, ds._have_x) and np.array_equal(db._have_u, ds._have_u)
    assert db.cost == ds.cost and db.stage == ds.stage == T
    topics_b = [t for t, _ in out_b]
    assert sorted(topics_b) == sorted(t for t, _ in out_s) and TRAILS_TOPIC in topics_b


def test_a_batch_repeated_or_past_the_team_is_counted_once(run) -> None:
    """A batch sent again (a rejoin) adds no agent twice; rows past the team are not drawn."""
    sc, sim = run
    d = Derived(sc, trail_period_s=0.0)
    rows = BatchRows(0, 40, sim.x[0, 40:60], np.zeros((20, sc.d_u)), np.zeros(sc.d_x))
    d.on_batch(rows, 0.0, 0, 1)
    d.on_batch(rows, 0.0, 0, 2)
    assert d._nx[0] == 20 and d._have_x[0].sum() == 20
    past = np.vstack([sim.x[0, 50:60], np.ones((5, sc.d_x))])  # agents 50..64 of a 60-agent team
    d.on_batch(BatchRows(0, 50, past, np.zeros((15, sc.d_u)), np.zeros(sc.d_x)), 0.0, 0, 3)
    assert d._nx[0] == 20 and np.array_equal(d.x[0, 50:60], sim.x[0, 50:60])
    d.on_batch(BatchRows(0, -5, sim.x[0, :10] * 0 + np.vstack([np.ones((5, 2)), sim.x[0, :5]]),
                         np.zeros((10, sc.d_u)), np.zeros(sc.d_x)), 0.0, 0, 4)
    assert d._nx[0] == 25 and np.array_equal(d.x[0, :5], sim.x[0, :5])
