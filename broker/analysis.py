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

import contextlib
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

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
)

__all__ = ["ARRAYS", "analyze", "trajectory_from_log", "scalars", "consistency", "segments"]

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
        except ProtocolError:
            malformed += 1
            continue
        out.append((s.key, len(s.payload), msg))
    return out, malformed


def _sizes(sc: Scenario | None,
           msgs: list[tuple[str, int, Message]]) -> tuple[int, int, int, int, np.ndarray]:
    """n, T, d_x, d_u and alpha: from the scenario, else from the messages themselves."""
    if sc is not None:
        return sc.n, sc.T, sc.d_x, sc.d_u, sc.alpha
    states = [m for _, _, m in msgs if isinstance(m, State)]
    params = [m for _, _, m in msgs if isinstance(m, Params)]
    if not states:
        raise LogError("the log holds no scenario and no State messages; nothing to rebuild")
    n = params[0].n if params else max(m.sender for m in states) + 1
    T = max(m.step for m in states) + 1
    alpha = np.ones(n)
    for _, _, m in msgs:
        if isinstance(m, Register) and 0 <= m.sender < n:
            alpha[m.sender] = m.alpha
    return n, T, len(states[0].x), len(states[0].u_prev), alpha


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

    Returns scalars (``cost``, ``max_violation`` — None unless every state was recorded —,
    ``deep_state_error``: the largest |broadcast x̄ₜ − (1/n)Σαᵢxᵢ,ₜ|∞, 0 for broadcast runs),
    the arrays of :data:`ARRAYS`, the events, ``duplicates`` (messages recorded twice, read once),
    ``conflicts``, ``states_repeated`` (a step's State of an agent sent again, e.g. after a
    restart: the first one is used), and ``traffic``: per channel the messages and bytes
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
    n, T, d_x, d_u, alpha = _sizes(sc, msgs)

    x = np.full((T, n, d_x), np.nan)
    u = np.zeros((T, n, d_u))
    seen_x = np.zeros((T, n), dtype=bool)
    seen_u = np.zeros((max(T - 1, 0), n), dtype=bool)
    xbar_b = np.full((T, d_x), np.nan)
    repeated = 0
    events: list[dict[str, Any]] = []
    reports: dict[int, dict[str, int]] = {}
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
        elif isinstance(m, Deep) and 0 <= m.step < T and np.isnan(xbar_b[m.step]).all():
            xbar_b[m.step] = m.xbar
        elif isinstance(m, Event):
            events.append({"kind": m.kind, "agent": m.agent, "step": m.step, "text": m.text,
                           "sender": m.sender, "stamp_ns": m.stamp_ns})
        elif isinstance(m, Report):
            with contextlib.suppress(ValueError, AttributeError, TypeError):
                reports[m.sender] = {k: int(v) for k, v in json.loads(m.per_key).items()}
        elif isinstance(m, Round):
            rounds += 1

    complete = bool(seen_x.all() and seen_u.all())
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
        "states_repeated": repeated, "duplicates": seen.duplicates, "conflicts": seen.conflicts,
        "cost": st.cost(x, u) if complete and st is not None else None,
        "max_violation": st.violation(x, u) if complete and st is not None else None,
        "consistency": consistency(st, msgs) if st is not None else None,
        "deep_state_error": deep_err, "consensus_rounds": rounds,
        "messages": sum(written.values()), "bytes": sum(t["bytes"] for t in traffic.values()),
        "malformed": malformed, "published": dict(published), "missing": missing,
        "lost_with_killed_senders": lost_killed,
        "recorder_complete": None if recorder is None else recorder.get("complete"),
        "events": events, "traffic": traffic,
        "run_ended": RunDir(path).ended() if path.is_dir() else None,
        "x": x, "u": u, "xbar": xbar, "xbar_broadcast": xbar_b,
    }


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


def consistency(st: TeamStructure, msgs: list[tuple[str, int, Message]], tol: float = 1e-9) -> dict[str, Any]:
    """The history check of a recorded run (0 violations on every clean or recovered run).

    ``violations`` counts: aggregates unequal to the aggregate of the recorded contributions of
    their step (when every contribution of that step is recorded), contributions unequal to the
    agent's loadings times its state, states that do not follow the agent's plant with its
    recorded action and noise, and (agent, step) or step recorded twice with different content,
    or missing between an agent's first and last recorded step. ``first`` lists the first few.
    """
    sc = st.sc
    n, T, m, d = sc.n, sc.T, st.m, sc.d_x
    states: dict[tuple[int, int], list[State]] = defaultdict(list)
    deeps: dict[int, list[Deep]] = defaultdict(list)
    for _, _, msg in msgs:
        if isinstance(msg, State) and 0 <= msg.sender < n and 0 <= msg.step < T:
            states[(msg.step, msg.sender)].append(msg)
        elif isinstance(msg, Deep) and 0 <= msg.step < T:
            deeps[msg.step].append(msg)
    found: list[str] = []
    counts = {"aggregate": 0, "contribution": 0, "plant": 0, "duplicate": 0, "missing": 0}

    def bad(kind: str, text: str) -> None:
        counts[kind] += 1
        if len(found) < 20:
            found.append(f"{kind}: {text}")

    def close(a, b) -> bool:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol * np.maximum(1.0, np.abs(b))))

    one: dict[tuple[int, int], State] = {}
    for (k, i), got in states.items():
        if any(g.x != got[0].x or g.contrib != got[0].contrib or g.u_prev != got[0].u_prev for g in got[1:]):
            bad("duplicate", f"agent {i} step {k}: {len(got)} different states")
        one[(k, i)] = got[0]
    for k, got in deeps.items():
        if any(g.X != got[0].X or g.xbar != got[0].xbar for g in got[1:]):
            bad("duplicate", f"step {k}: {len(got)} different aggregates")
    members = {}
    for (k, i), s in sorted(one.items()):
        phase = sc.phase_index(k)
        mb = members.get((i, phase)) or members.setdefault((i, phase), st.member(i, phase))
        if not close(s.contrib, st.contribution(mb, np.array(s.x)).reshape(-1)):
            bad("contribution", f"agent {i} step {k}: the contribution is not c_i x_i'")
        prev = one.get((k - 1, i))
        if prev is not None:
            w = agent_noise(sc.seed, i, sc.T, d, sc.noise_std)[k - 1]
            want = (np.array(prev.x)[None, :] @ mb.A.T + np.array(s.u_prev)[None, :] @ mb.B.T)[0] + w
            if not close(s.x, want):
                bad("plant", f"agent {i} step {k}: x does not follow the plant from step {k - 1}")
    for i in range(n):
        steps = sorted(k for (k, j) in one if j == i)
        if steps:
            for k in sorted(set(range(steps[0], steps[-1] + 1)) - set(steps)):
                bad("missing", f"agent {i} step {k}")
    for k, got in deeps.items():
        if all((k, i) in one for i in range(n)):
            contrib = np.stack([np.array(one[(k, i)].contrib).reshape(m, d) for i in range(n)])
            if not close(np.array(got[0].X).reshape(m, d), st.aggregate(contrib)):
                bad("aggregate", f"step {k}: the broadcast aggregate is not that of the recorded states")
    return {"violations": sum(counts.values()), "by_kind": counts, "first": found}
