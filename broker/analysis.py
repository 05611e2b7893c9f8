"""A run rebuilt from its MCAP log alone: trajectories, cost, violations, deep-state error, traffic.

Everything comes from the recorded raw payloads (decoded by the wire module) and the scenario in
the log's metadata, and goes through the same functions as the run's summary (the team
structure's ``cost``, ``violation`` and ``deep_series``) on the same arrays: x (T, n, d_x) from
the State of each step, u (T, n, d_u) from the next step's ``u_prev`` with u_T = 0. So a complete
log gives the summary's cost and max violation exactly.

The history checker (:func:`consistency`) reads the log as evidence: every recorded aggregate
equals the aggregate of the recorded contributions of its step, every contribution is its
agent's loadings times its state, every agent's states follow its plant with its recorded
actions and noise, and no step is missing or recorded twice with different content.

A run may span several segments (the recorder was restarted): they are read in order, and a
message recorded twice (same key, seq, stamp and bytes: the copies a restarted recorder gets
again from the publishers' caches; broker/recording/dedup.py) is read once. Such copies are
counted as ``duplicates``, never as messages nor as consistency violations; ``conflicts``
counts messages with the identity of another but other bytes (kept: the history checker
compares their content).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from deepteams.broker.recording.batches import BatchRows, batch_rows
from deepteams.broker.recording.dedup import Seen
from deepteams.broker.recording.layout import META_REPORT, META_RUN, key_kind, scenario_from_metadata
from deepteams.broker.recording.reader import read_metadata
from deepteams.broker.replay import iter_raw, segments
from deepteams.common.control.gauge import deep
from deepteams.common.errors import ConfigError, LogError, ProtocolError
from deepteams.common.model.noise import agent_noise
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.results import Trajectory
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.runtime.views import lost_with_killed
from deepteams.common.structures import TeamStructure, structure_of
from deepteams.common.wire import (
    Batch,
    Deep,
    Event,
    Keys,
    Message,
    Params,
    Register,
    Report,
    Round,
    Shapes,
    State,
    decode,
    newer_report,
    report_counts,
)

__all__ = ["ARRAYS", "analyze", "agent_rows", "trajectory_from_log", "scalars", "consistency", "segments"]

MISSING_LISTED = 1000
"""``states_missing_by_agent`` lists at most this many agents (the lowest ids); ``agents_missing_states``
counts them all."""

ARRAYS = ("x", "u", "xbar", "xbar_broadcast")
"""Keys of :func:`analyze`'s result that hold numpy arrays."""


def _run_id(meta: dict[str, dict[str, str]], path: Path) -> str:
    run = meta.get(META_RUN, {}).get("run")
    if not run:
        raise LogError(f"{path}: no {META_RUN} metadata; not a deepteams recording")
    return run


def _decoded(paths: list[Path], keys: Keys, shapes: Shapes | None,
             seen: Seen | None = None) -> tuple[list[tuple[str, int, Message]], int]:
    out: list[tuple[str, int, Message]] = []
    malformed = 0
    seen = seen if seen is not None else Seen()  # one for all segments: duplicates across them
    for s in (s for path in paths for s in iter_raw(path, seen=seen)):  # segment after segment
        if s.payload is None:
            continue
        cls, sender = key_kind(keys, s.key)
        try:
            msg = decode(s.payload, shapes, expect=cls, sender=sender)
            if isinstance(msg, Batch):  # rows that fit its group and the run's sizes
                _batch(keys, s.key, msg, shapes)
        except ProtocolError:
            malformed += 1
            continue
        out.append((s.key, len(s.payload), msg))
    return out, malformed


def _batch(keys: Keys, key: str, msg: Batch, shapes: Shapes | None) -> BatchRows:
    """A recorded batch's rows (:func:`.recording.batches.batch_rows`), checked against the
    run's sizes when known."""
    if shapes is None:
        return batch_rows(keys, key, msg)
    return batch_rows(keys, key, msg, shapes.d_x, shapes.d_u, shapes.m or None)


def _sizes(sc: Scenario | None, msgs: list[tuple[str, int, Message]],
           keys: Keys) -> tuple[int, int, int, int, np.ndarray]:
    """n, T, d_x, d_u and alpha: from the scenario, else from the messages themselves."""
    if sc is not None:
        return sc.n, sc.T, sc.d_x, sc.d_u, sc.alpha
    rows: list[BatchRows] = []
    params = [m for _, _, m in msgs if isinstance(m, Params)]
    for key, _, m in msgs:
        if isinstance(m, State):
            rows.append(BatchRows(m.step, m.sender, np.asarray(m.x, dtype=float)[None, :],
                                  np.asarray(m.u_prev, dtype=float)[None, :], np.asarray(m.contrib)))
        elif isinstance(m, Batch):
            rows.append(batch_rows(keys, key, m))
    if not rows:
        raise LogError("the log holds no scenario and no State or Batch messages; nothing to rebuild")
    n = params[0].n if params else max(r.first + r.count for r in rows)
    T = max(r.step for r in rows) + 1
    alpha = np.ones(n)
    for _, _, m in msgs:
        if isinstance(m, Register) and 0 <= m.sender < n:
            alpha[m.sender] = m.alpha
    return n, T, rows[0].x.shape[1], rows[0].u_prev.shape[1], alpha


def _json_meta(meta: dict, record: str, field: str, default: Any) -> Any:
    """A JSON field of a metadata record; a damaged one is a LogError naming it."""
    text = meta.get(record, {}).get(field)
    if not text:
        return default
    try:
        return json.loads(text)
    except ValueError as e:
        raise LogError(f"metadata {record}.{field} is not JSON ({e}): the file is damaged") from e


def analyze(path: str | Path) -> dict[str, Any]:
    """Rebuild the run recorded at ``path``.

    A group's Batch counts as the States of its agents (one row each). Returns scalars
    (``cost``, ``max_violation`` — None unless every state was recorded —,
    ``deep_state_error``: the largest |broadcast x̄ₜ − (1/n)Σαᵢxᵢ,ₜ|∞, 0 for broadcast runs),
    the arrays of :data:`ARRAYS`, the events, ``duplicates`` (messages recorded twice, read once),
    ``conflicts``, ``states_repeated`` (a step's State of an agent sent again, e.g. after a
    restart: the first one is used), ``states_missing`` (agent-steps never recorded),
    ``agents_missing_states`` and ``states_missing_by_agent`` (agent -> how many, for at most
    :data:`MISSING_LISTED` agents), and ``traffic``: per channel the messages and bytes
    in total and per step (``*_per_step``, shape (T,); traffic outside steps 0..T-1 apart).
    """
    path = Path(path)
    try:
        files = segments(path)
    except ConfigError as exc:  # no recording: say at least how the run ended, if it did
        ended = RunDir(path).ended() if path.is_dir() else None
        if ended is None:
            raise
        raise ConfigError(exc.field, f"{exc.problem}; the run: {ended}") from None
    meta = read_metadata(files[0])
    keys = Keys(_run_id(meta, files[0]))
    sc = scenario_from_metadata(meta, files[0])
    st = structure_of(sc) if sc is not None else None
    shapes = st.shapes if st is not None else None
    seen = Seen()
    msgs, malformed = _decoded(files, keys, shapes, seen)
    n, T, d_x, d_u, alpha = _sizes(sc, msgs, keys)

    x = np.full((T, n, d_x), np.nan)
    u = np.zeros((T, n, d_u))
    seen_x = np.zeros((T, n), dtype=bool)
    seen_u = np.zeros((max(T - 1, 0), n), dtype=bool)
    xbar_b = np.full((T, d_x), np.nan)
    repeated = 0
    events: list[dict[str, Any]] = []
    reports: dict[int, dict[str, int]] = {}
    report_ids: dict[int, tuple[int, int]] = {}
    rounds = 0
    traffic: dict[str, dict[str, Any]] = {}
    recorded: dict[str, set[int]] = defaultdict(set)
    for key, size, m in msgs:
        recorded[key].add(m.seq)
        t = traffic.get(key)
        if t is None:
            t = traffic[key] = {"messages": 0, "bytes": 0, "messages_per_step": np.zeros(T, dtype=int),
                                "bytes_per_step": np.zeros(T, dtype=int),
                                "outside_steps": {"messages": 0, "bytes": 0}}
        t["messages"] += 1
        t["bytes"] += size
        if 0 <= m.step < T:
            t["messages_per_step"][m.step] += 1
            t["bytes_per_step"][m.step] += size
        else:
            t["outside_steps"]["messages"] += 1
            t["outside_steps"]["bytes"] += size
        if isinstance(m, State) and 0 <= m.sender < n and 0 <= m.step < T:
            k, i = m.step, m.sender
            if seen_x[k, i]:
                repeated += 1
                continue
            x[k, i], seen_x[k, i] = m.x, True
            if k >= 1:
                u[k - 1, i], seen_u[k - 1, i] = m.u_prev, True
        elif isinstance(m, Batch) and 0 <= m.step < T:  # its agents' rows, as their States
            r = _batch(keys, key, m, shapes)
            k, ids = r.step, r.ids
            inside = ids < n
            ids = ids[inside]
            new = ~seen_x[k, ids]
            repeated += int(ids.size - new.sum())
            fresh = ids[new]
            x[k, fresh], seen_x[k, fresh] = r.x[inside][new], True
            if k >= 1:
                u[k - 1, fresh], seen_u[k - 1, fresh] = r.u_prev[inside][new], True
        elif isinstance(m, Deep) and 0 <= m.step < T and np.isnan(xbar_b[m.step]).all():
            xbar_b[m.step] = m.xbar
        elif isinstance(m, Event):
            events.append({"kind": m.kind, "agent": m.agent, "step": m.step, "text": m.text,
                           "sender": m.sender, "stamp_ns": m.stamp_ns})
        elif isinstance(m, Report):
            # Only on its sender's report key (a Report below another key of its own, as the
            # recorder has it, is not its counts) and well formed, the sender's newest.
            per_key = report_counts(m)
            if per_key is not None and key_kind(keys, key) == (Report, m.sender) \
                    and newer_report(m, report_ids):
                reports[m.sender] = per_key
        elif isinstance(m, Round):
            rounds += 1

    complete = bool(seen_x.all() and seen_u.all())
    per_agent = (~seen_x).sum(axis=0)
    short = np.flatnonzero(per_agent)
    if st is not None:
        xbar = st.deep_series(np.nan_to_num(x, nan=np.nan))
    else:
        xbar = np.stack([deep(x[k], alpha) for k in range(T)]) if T else np.zeros((0, d_x))
    both = np.isfinite(xbar_b).all(axis=1) & np.isfinite(xbar).all(axis=1)
    deep_err = float(np.max(np.abs(xbar_b[both] - xbar[both]), initial=0.0)) if both.any() else None

    published: dict[str, int] = defaultdict(int)
    for per_key in reports.values():
        for k, v in per_key.items():
            published[k] += v
    written = {k: t["messages"] for k, t in traffic.items()}
    missing = sum(max(p - written.get(k, 0), 0) for k, p in published.items())
    # A killed sender's last message that never left it (bus.Outbox.persist) is counted apart.
    lost_killed = lost_with_killed(path, recorded) if missing and path.is_dir() else 0
    missing = max(missing - lost_killed, 0)
    for t in traffic.values():
        t["messages_per_step"] = t["messages_per_step"].tolist()
        t["bytes_per_step"] = t["bytes_per_step"].tolist()
    recorder = _json_meta(meta, META_REPORT, "report", None)
    params = _json_meta(meta, META_RUN, "params", {})
    return {
        "file": str(path), "run": keys.run, "scenario": sc.name if sc is not None else None,
        "params": params, "n": n, "T": T, "d_x": d_x, "d_u": d_u,
        "complete": complete, "states_missing": int((~seen_x).sum()),
        "agents_missing_states": int(short.size),
        "states_missing_by_agent": {int(i): int(per_agent[i]) for i in short[:MISSING_LISTED]},
        "states_repeated": repeated, "duplicates": seen.duplicates, "conflicts": seen.conflicts,
        "cost": st.cost(x, u) if complete and st is not None else None,
        "max_violation": st.violation(x, u) if complete and st is not None else None,
        "consistency": consistency(st, msgs, keys=keys) if st is not None else None,
        "deep_state_error": deep_err, "consensus_rounds": rounds,
        "messages": sum(written.values()), "bytes": sum(t["bytes"] for t in traffic.values()),
        "malformed": malformed, "published": dict(published), "missing": missing,
        "lost_with_killed_senders": lost_killed,
        "recorder_complete": None if recorder is None else recorder.get("complete"),
        "events": events, "traffic": traffic,
        "run_ended": RunDir(path).ended() if path.is_dir() else None,
        "x": x, "u": u, "xbar": xbar, "xbar_broadcast": xbar_b,
    }


def agent_rows(path: str | Path) -> dict[str, np.ndarray]:
    """Every agent state recorded at ``path`` (a file or a run directory), one row each, in the
    order recorded: a State is one row, a group's Batch one row per agent (taken apart in
    whole arrays). Keys ``step``, ``agent`` (N,), ``x`` (N, d_x), ``u_prev`` (N, d_u). Copies
    a restarted recorder got again are read once; malformed samples are left out."""
    files = segments(path)
    meta = read_metadata(files[0])
    keys = Keys(_run_id(meta, files[0]))
    sc = scenario_from_metadata(meta, files[0])
    shapes = structure_of(sc).shapes if sc is not None else None
    msgs, _ = _decoded(files, keys, shapes)
    rows = [r for r in (_rows_of(keys, key, m, shapes) for key, _, m in msgs) if r is not None]
    if not rows:
        d_x, d_u = (sc.d_x, sc.d_u) if sc is not None else (0, 0)
        return {"step": np.zeros(0, dtype=int), "agent": np.zeros(0, dtype=int),
                "x": np.zeros((0, d_x)), "u_prev": np.zeros((0, d_u))}
    return {"step": np.concatenate([np.full(r.count, r.step) for r in rows]),
            "agent": np.concatenate([r.ids for r in rows]),
            "x": np.concatenate([r.x for r in rows]), "u_prev": np.concatenate([r.u_prev for r in rows])}


def _rows_of(keys: Keys, key: str, m: Message, shapes: Shapes | None) -> BatchRows | None:
    if isinstance(m, Batch):
        return _batch(keys, key, m, shapes)
    if isinstance(m, State):
        return BatchRows(m.step, m.sender, np.asarray(m.x, dtype=float)[None, :],
                         np.asarray(m.u_prev, dtype=float)[None, :], np.asarray(m.contrib, dtype=float))
    return None


def scalars(result: dict[str, Any]) -> dict[str, Any]:
    """``result`` without its arrays: what ``deepteams analyze --json`` prints."""
    return {k: v for k, v in result.items() if k not in ARRAYS}


def trajectory_from_log(path: str | Path) -> Trajectory:
    """The recorded run as a :class:`Trajectory` (for ``deepteams plot FILE.mcap``)."""
    res = analyze(path)
    first = segments(path)[0]
    sc = scenario_from_metadata(read_metadata(first), first)
    s = sc.s if sc is not None else np.full_like(res["xbar"], np.nan)
    attacked = np.array(sc.attacked_agents if sc is not None else (), dtype=int)
    meta = {k: res[k] for k in ("file", "run", "scenario", "n", "T", "cost", "max_violation",
                                "deep_state_error", "complete", "messages", "bytes")}
    return Trajectory(x=res["x"], u=res["u"], xbar=res["xbar"], s=s, attacked=attacked, meta=meta)


def _loadings(st: TeamStructure, phase: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every agent's loadings c_i (n, m) and plant A_i (n, d, d), B_i (n, d, d_u) of ``phase``."""
    members = [st.member(i, phase) for i in range(st.sc.n)]
    return (np.stack([mb.c for mb in members]), np.stack([mb.A for mb in members]),
            np.stack([mb.B for mb in members]))


def consistency(st: TeamStructure, msgs: list[tuple[str, int, Message]], tol: float = 1e-9,
                keys: Keys | None = None) -> dict[str, Any]:
    """The history check of a recorded run (0 violations on every clean or recovered run).

    ``violations`` counts: aggregates unequal to the aggregate of the recorded contributions of
    their step (when every agent's state of that step is recorded: the States' contributions
    and the groups' partials), contributions unequal to the agent's loadings times its state
    (a State's c_i x_i'; a batch's partial against the sum of its agents'), states that do not
    follow the agent's plant with its recorded action and noise, and (agent, step) or step
    recorded twice with different content, or missing between an agent's first and last
    recorded step. ``first`` lists the first few. A group's Batch is its agents' States, one
    row each (``keys``: the run's, to read the group of a batch's key; without them batches
    are left out). Vectorized over agents: a run of 10^5 agents is checked in seconds.
    """
    sc = st.sc
    n, T, m, d, du = sc.n, sc.T, st.m, sc.d_x, sc.d_u
    x = np.full((T, n, d), np.nan)
    u = np.full((T, n, du), np.nan)
    have = np.zeros((T, n), dtype=bool)
    one: dict[tuple[int, int], State] = {}  # (step, agent) -> its first State
    batches: dict[tuple[int, int], BatchRows] = {}  # (step, first agent) -> its first batch
    deeps: dict[int, list[Deep]] = defaultdict(list)
    found: list[str] = []
    counts = {"aggregate": 0, "contribution": 0, "plant": 0, "duplicate": 0, "missing": 0}

    def bad(kind: str, text: str, times: int = 1) -> None:
        counts[kind] += times
        if len(found) < 20:
            found.append(f"{kind}: {text}")

    def close(a, b) -> bool:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol * np.maximum(1.0, np.abs(b))))

    def same(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # per row: equal bit for bit
        return (a == b).all(axis=1)

    for key, _, msg in msgs:
        if isinstance(msg, State) and 0 <= msg.sender < n and 0 <= msg.step < T:
            k, i = msg.step, msg.sender
            first = one.get((k, i))
            if first is not None:
                if msg.x != first.x or msg.contrib != first.contrib or msg.u_prev != first.u_prev:
                    bad("duplicate", f"agent {i} step {k}: different states")
                continue
            if have[k, i]:  # also in a batch
                if not (np.array_equal(x[k, i], msg.x) and (k == 0 or np.array_equal(u[k, i], msg.u_prev))):
                    bad("duplicate", f"agent {i} step {k}: a State unlike its group's batch")
                continue
            one[(k, i)] = msg
            x[k, i], u[k, i], have[k, i] = msg.x, msg.u_prev, True
        elif isinstance(msg, Batch) and keys is not None and 0 <= msg.step < T:
            try:
                r = batch_rows(keys, key, msg, d, du, m)
            except ProtocolError:
                continue  # malformed: counted by analyze
            k, ids = r.step, r.ids
            if ids[-1] >= n:
                continue
            first_batch = batches.get((k, r.first))
            if first_batch is not None:
                if not (np.array_equal(first_batch.x, r.x) and np.array_equal(first_batch.u_prev, r.u_prev)
                        and np.array_equal(first_batch.partial, r.partial)):
                    bad("duplicate", f"group {r.first}-{ids[-1]} step {k}: different batches")
                continue
            batches[(k, r.first)] = r
            known = have[k, ids]
            if known.any():  # agents whose State (or another batch) came first
                differ = known & ~(same(x[k, ids], r.x) & (same(u[k, ids], r.u_prev) if k else True))
                if differ.any():
                    bad("duplicate", f"group {r.first}-{ids[-1]} step {k}: rows unlike their agents' "
                        f"states ({int(differ.sum())})", int(differ.sum()))
            fresh = ids[~known]
            x[k, fresh], u[k, fresh], have[k, fresh] = r.x[~known], r.u_prev[~known], True
        elif isinstance(msg, Deep) and 0 <= msg.step < T:
            deeps[msg.step].append(msg)
    for k, got in deeps.items():
        if any(g.X != got[0].X or g.xbar != got[0].xbar for g in got[1:]):
            bad("duplicate", f"step {k}: {len(got)} different aggregates")

    phases: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def phase_of(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = sc.phase_index(k)
        if p not in phases:
            phases[p] = _loadings(st, p)
        return phases[p]

    # Contributions: each State's against c_i x_i'; each batch's partial against its agents' sum.
    recorded = np.zeros((T, m, d))  # per step: the sum of the recorded contributions and partials
    covered = np.zeros(T, dtype=int)
    for (k, i), s in sorted(one.items()):
        C = phase_of(k)[0]
        c = np.array(s.contrib, dtype=float)
        if not close(c, np.outer(C[i], s.x).reshape(-1)):
            bad("contribution", f"agent {i} step {k}: the contribution is not c_i x_i'")
        if c.size == m * d:
            recorded[k] += c.reshape(m, d)
            covered[k] += 1
    for (k, a), r in sorted(batches.items()):
        C = phase_of(k)[0]
        want = np.einsum("im,id->md", C[r.ids], r.x)
        if not close(r.partial, want.reshape(-1)):
            bad("contribution", f"group {a}-{a + r.count - 1} step {k}: the partial is not the sum of "
                "c_i x_i' over its agents")
        recorded[k] += r.partial.reshape(m, d)
        covered[k] += r.count
    # The plant: x_k = A_i x_{k-1} + B_i u_{k-1} + w_{k-1}, for every agent recorded at both.
    if T > 1:
        noise = sc.noise_std != 0.0
        w = np.stack([agent_noise(sc.seed, i, sc.T, d, sc.noise_std) for i in range(n)], axis=1) \
            if noise else np.zeros((T - 1, n, d))
        for k in range(1, T):
            both = np.flatnonzero(have[k] & have[k - 1])
            if not both.size:
                continue
            _, A, B = phase_of(k)
            want = (np.einsum("nij,nj->ni", A[both], x[k - 1, both])
                    + np.einsum("nij,nj->ni", B[both], u[k, both]) + w[k - 1, both])
            off = ~(np.abs(x[k, both] - want) <= tol * np.maximum(1.0, np.abs(want))).all(axis=1)
            for i in both[off][:20]:
                bad("plant", f"agent {i} step {k}: x does not follow the plant from step {k - 1}", 0)
            counts["plant"] += int(off.sum())
    # Missing: between an agent's first and last recorded step.
    anyone = have.any(axis=0)
    if anyone.any():
        first_k = np.argmax(have, axis=0)
        last_k = T - 1 - np.argmax(have[::-1], axis=0)
        gaps = np.where(anyone, last_k - first_k + 1 - have.sum(axis=0), 0)
        for i in np.flatnonzero(gaps)[:20]:
            for k in range(first_k[i], last_k[i] + 1):
                if not have[k, i]:
                    bad("missing", f"agent {i} step {k}", 0)
        counts["missing"] += int(gaps.sum())
    # Aggregates: the mean of the step's contributions (TeamStructure.aggregate), when all are in.
    for k, got in deeps.items():
        if have[k].all() and covered[k] == n and not close(np.array(got[0].X).reshape(m, d), recorded[k] / n):
            bad("aggregate", f"step {k}: the broadcast aggregate is not that of the recorded states")
    return {"violations": sum(counts.values()), "by_kind": counts, "first": found}
