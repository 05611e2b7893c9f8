"""What a restart, a summary or a recorder reads of the journals: views, no files of their own.

An agent's checkpoint is its journaled States (step k, x_k, u_{k-1}, the largest slack so far)
and the aggregates X_{k-1} it acted on (facts ``X/<i>``, each written with the State it led
to); a consensus peer's rounds of a step are its journaled Rounds; its learned public
parameters are facts ``public/<i>/<phase>``; an agent's result is the fact ``result/<i>``.
An agent's action depends only on (step, state, aggregate, phase) and its noise stream is
seeded per agent and step, so resuming from the last State reproduces the fault-free run.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepteams.common.errors import ProtocolError
from deepteams.common.runtime.journal import FACT, Journal, JournalView, read_journal
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.wire import Keys, Shapes, State, decode, decode_round

__all__ = ["Resume", "resume_of", "aggregates_of", "note_aggregate", "rounds_of", "note_public", "public_of",
           "note_result", "result_of", "lost_with_killed", "agent_keys", "note_report", "report_of",
           "result_npz", "recording_report", "results_of", "group_results"]


@dataclass(frozen=True)
class Resume:
    """What a restarted agent knows of itself: the last step it reported and its history."""

    step: int
    slack: float
    x: np.ndarray  # x_step (d_x,)
    u_prev: np.ndarray  # u_{step-1} (d_u,)
    xs: dict[int, np.ndarray]  # every reported x_k
    us: dict[int, np.ndarray]  # every reported u_k (k < step)
    Xs: dict[int, np.ndarray]  # every aggregate X_k (m, d_x) the agent acted on (k < step)


def agent_keys(keys: Keys, i: int):
    """A predicate: is a key agent i's (one agent's part of a group's journal)."""
    prefix = keys.agent_prefix(i)
    return lambda key: key.startswith(prefix)


def note_aggregate(journal: Journal, i: int, k: int, X: np.ndarray) -> None:
    """Agent i acted on X (m, d_x) at step k: journaled with the State of step k + 1."""
    rec = np.concatenate(([float(k)], np.asarray(X, dtype=np.float64).reshape(-1)))
    journal.fact(f"X/{i}", rec.tobytes())


def aggregates_of(view: JournalView, i: int, m: int, d_x: int) -> dict[int, np.ndarray]:
    """Every aggregate X_k (m, d_x) that agent i (or the group it leads) acted on: the facts
    ``X/<i>`` of :func:`note_aggregate`."""
    Xs: dict[int, np.ndarray] = {}
    for body in view.facts(f"X/{i}"):
        rec = np.frombuffer(body, dtype=np.float64)
        if rec.size == 1 + m * d_x:
            Xs[int(rec[0])] = rec[1:].reshape(m, d_x).copy()
    return Xs


def resume_of(view: JournalView, keys: Keys, i: int, shapes: Shapes, m: int) -> Resume | None:
    """Agent i's checkpoint in ``view``; None before its first State."""
    d_x, d_u = shapes.d_x, shapes.d_u
    xs: dict[int, np.ndarray] = {}
    us: dict[int, np.ndarray] = {}
    last = None
    for r in view.sent(keys.state(i)):
        try:
            s = decode(r.body, shapes, expect=State, sender=i)
        except ProtocolError:
            continue
        xs[s.step] = np.array(s.x, dtype=float)
        if s.step > 0:
            us[s.step - 1] = np.array(s.u_prev, dtype=float)
        last = s
    if last is None:
        return None
    Xs = aggregates_of(view, i, m, d_x)
    k = last.step
    return Resume(step=k, slack=float(last.slack), x=xs[k], u_prev=us.get(k - 1, np.zeros(d_u)),
                  xs=xs, us=us, Xs=Xs)


def rounds_of(view: JournalView, keys: Keys, i: int, step: int,
              rounds: int) -> list[tuple[float, ...]] | None:
    """The iterates peer i sent in each round of ``step`` (its last of each), or None unless
    every round of the step is there."""
    z: dict[int, tuple[float, ...]] = {}
    for r in view.sent(keys.round(i)):
        try:
            k, rnd, zs = decode_round(r.body, i)
        except ProtocolError:
            continue
        if k == step and 0 <= rnd < rounds:
            z[rnd] = tuple(zs)
    return [z[r] for r in range(rounds)] if len(z) == rounds else None


def note_public(journal: Journal, i: int, phase: int, public: np.ndarray) -> None:
    journal.fact(f"public/{i}/{phase}", np.asarray(public, dtype=np.float64).tobytes())
    journal.flush()


def public_of(view: JournalView, i: int, phase: int) -> np.ndarray | None:
    body = view.fact(f"public/{i}/{phase}")
    return None if body is None else np.frombuffer(body, dtype=np.float64).copy()


def note_result(journal: Journal, i: int, x: np.ndarray, u: np.ndarray, xhat: np.ndarray, meta: dict) -> None:
    """Agent i's result (its trajectory, the deep state it acted on, its counters), at its end."""
    buf = io.BytesIO()
    np.savez(buf, x=x, u=u, xhat=xhat, meta=np.array(json.dumps(meta)))
    journal.fact(f"result/{i}", buf.getvalue())
    journal.flush()


def result_npz(run_dir: Path, i: int):
    """Agent i's result as the ``np.load`` of its npz (``x``, ``u``, ``xhat``, ``meta``), or None
    (also None for a result that cannot be read)."""
    body = read_journal(RunDir(run_dir).journal_of(i)).fact(f"result/{i}")
    old = Path(run_dir) / "agents" / f"{i}.npz"  # a run directory of the layout before state/
    try:
        if body is not None:
            return np.load(io.BytesIO(body))
        return np.load(old) if old.exists() else None
    except (OSError, ValueError):
        return None


def recording_report(run_dir: Path, segment: int = 0) -> dict:
    """The report of the recorder of segment ``segment`` of a supervised run ({} if none)."""
    old = "recording.json" if segment == 0 else f"recording.{segment}.json"
    return report_of(RunDir(run_dir).recorder, f"report/{segment}", legacy=Path(run_dir) / old)


def result_of(run_dir: Path, i: int) -> dict | None:
    """Agent i's result: ``x``, ``u``, ``xhat`` and ``meta`` (a dict), or None. Reads a
    batched group's result (its row of the group's) and a run directory of the layout before
    ``state/`` (``agents/<i>.npz``) too."""
    z = result_npz(run_dir, i)
    if z is None:
        path = RunDir(run_dir).journal_of(i)
        if path.name.startswith("agents-"):
            return group_results(read_journal(path)).get(i)
        return None
    try:
        with z:
            return {"x": z["x"], "u": z["u"], "xhat": z["xhat"] if "xhat" in z.files else None,
                    "meta": json.loads(str(z["meta"]))}
    except (OSError, ValueError, KeyError):
        return None


def group_results(view: JournalView) -> dict[int, dict]:
    """Every agent's result in a batched group's journal (the fact ``results/<a>-<b>``), as
    :func:`result_of` gives it: the group's counters go to its first agent (so that sums over
    agents count them once), its CPU times are shared evenly."""
    out: dict[int, dict] = {}
    for r in view.records:
        if r.kind != FACT or not r.key.startswith("results/"):
            continue
        try:
            with np.load(io.BytesIO(r.body)) as z:
                x, u, xhat, meta = z["x"], z["u"], z["xhat"], json.loads(str(z["meta"]))
            a, b = (int(v) for v in meta["agents"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        K = b - a + 1
        if x.shape[1] != K:
            continue
        share = {f: int(meta.get(f, 0)) // K for f in ("solve_ns", "msg_ns", "cpu_ns")}
        for j in range(K):
            mine = dict(meta, agent=a + j, **share)
            if j:
                mine.update(messages=0, bytes=0)
            out[a + j] = {"x": x[:, j], "u": u[:, j], "xhat": xhat, "meta": mine}
    return out


def results_of(run_dir: Path, n: int) -> dict[int, dict]:
    """Every agent's result (:func:`result_of`) of a run directory, each journal read once."""
    rd = RunDir(run_dir)
    out: dict[int, dict] = {}
    for path in rd.journals():
        if path.name.startswith("agents-"):
            out.update(group_results(read_journal(path)))
    for i in range(n):
        if i not in out:
            res = result_of(run_dir, i)
            if res is not None:
                out[i] = res
    return out


def lost_with_killed(run_dir: Path, recorded: dict[str, set[int]]) -> int:
    """Messages that were the last of a killed process on their key and are not in the
    recording (``recorded``: key -> the sequence numbers recorded): they never left their
    process (journaled before the put, killed before Zenoh sent them)."""
    lost = 0
    for f in RunDir(run_dir).journals():
        for key, seqs in read_journal(f).killed_last().items():
            lost += sum(1 for s in set(seqs) if s not in recorded.get(key, set()))
    return lost


def note_report(journal: Journal, report: dict, name: str = "report") -> None:
    """A process's closing report (the server's summary, a recorder segment's totals)."""
    journal.fact(name, json.dumps(report).encode())
    journal.flush()


def report_of(path: Path, name: str = "report", legacy: Path | None = None) -> dict:
    """The last report ``name`` in the journal ``path`` ({} if none; ``legacy``: the file that
    held it before ``state/``)."""
    got = read_journal(path).fact_json(name)
    if got is None and legacy is not None and legacy.exists():
        try:
            got = json.loads(legacy.read_text())
        except (OSError, ValueError):
            got = None
    return got if isinstance(got, dict) else {}
