"""One large ``deepteams run``: launch, stepping, the recording, and memory per agent (PSS).

    .venv/bin/python benchmarks/bench_scale.py [--n 1000] [--steps 5] [--out RUN_DIR]
        [--interval 2] [-- EXTRA deepteams run ARGS ...]

Runs ``deepteams run --n N --steps T --json --no-progress --out RUN_DIR`` as a subprocess and,
while it runs, samples the proportional set size (``Pss:`` of /proc/<pid>/smaps_rollup: shared
pages divided among the processes that share them, so the forked agents' copy-on-write pages
count once in total) of every child of the supervisor (/proc/<pid>/task/*/children, from the
first fork on) and of the supervisor: the cloud server and the recorder are told apart by
RUN_DIR/pids.json, every other child is an agent. A round of samples reads n + 3 small files;
rounds are ``--interval`` seconds apart, so the sampling costs the run little. Each process's
figure is its largest sample.

Prints one JSON object: the run's launch_s, steps_per_s, wall_s and status, the recording
(complete, written, missing, senders_unreported, the size of every MCAP segment in bytes and
per agent), the per-agent PSS (mean, median, max over the agents, in KiB, and the team's total
at the round with the largest total, in MiB) and the server's, recorder's and supervisor's PSS.
A figure, not a timed test: on a shared machine rerun it and compare within one session.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sessions import pss_kib  # noqa: E402  (the process's PSS in KiB, None once gone)


def _children(pid: int) -> list[int]:
    """The live children of ``pid`` (/proc/<pid>/task/*/children), as soon as they are forked."""
    kids: list[int] = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                kids += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return kids


def _named(out: Path) -> dict[str, int]:
    """The server's and the recorder's pids from RUN_DIR/pids.json (written by the supervisor)."""
    try:
        named = json.loads((out / "pids.json").read_text())
    except (OSError, ValueError):
        return {}  # not written yet (or being replaced)
    return {r: int(named[r]) for r in ("server", "recorder") if r in named}


class Sampler:
    """The largest PSS seen per process, and the agents' largest total over one round.

    Every child of the supervisor is sampled; which are the server and the recorder is known
    for sure only at the end (the recorder is named in pids.json after the agents' forks), so
    a round's agent total leaves out the pids named so far and :meth:`figures` the final ones."""

    def __init__(self, supervisor: int) -> None:
        self.supervisor = supervisor
        self.peak: dict[int, int] = {}
        self.named: dict[str, int] = {}
        self.team_total_kib = 0
        self.rounds = 0
        self.most_alive = 0  # the most agents alive in one round

    def sample(self, out: Path) -> None:
        self.named.update(_named(out))
        total = alive = 0
        for pid in [self.supervisor, *_children(self.supervisor)]:
            v = pss_kib(pid)
            if v is None:
                continue
            self.peak[pid] = max(self.peak.get(pid, 0), v)
            if pid != self.supervisor and pid not in self.named.values():
                alive += 1
                total += v
        self.rounds += 1
        self.most_alive = max(self.most_alive, alive)
        self.team_total_kib = max(self.team_total_kib, total)

    def figures(self, out: Path) -> dict:
        self.named.update(_named(out))
        roles = {**self.named, "supervisor": self.supervisor}
        per = sorted(v for pid, v in self.peak.items() if pid not in roles.values())
        return {
            "agents_sampled": len(per), "rounds": self.rounds, "most_agents_alive": self.most_alive,
            "agent_pss_kib_mean": round(statistics.fmean(per)) if per else None,
            "agent_pss_kib_median": round(statistics.median(per)) if per else None,
            "agent_pss_kib_max": per[-1] if per else None,
            "agents_pss_mib_total": round(self.team_total_kib / 1024, 1),
            **{f"{role}_pss_kib": self.peak.get(pid) for role, pid in sorted(roles.items())},
        }


def run(n: int, steps: int, out: Path, interval: float, timeout: float, extra: list[str]) -> dict:
    exe = Path(sys.executable).with_name("deepteams")
    cmd = [str(exe) if exe.exists() else "deepteams", "run", "--n", str(n), "--steps", str(steps),
           "--json", "--no-progress", "--out", str(out), "--timeout", str(timeout), *extra]
    (out / "pids.json").unlink(missing_ok=True)  # an earlier run's
    t0 = time.monotonic()
    with tempfile.TemporaryFile() as outf, tempfile.TemporaryFile() as err:
        # Files, not pipes: the summary of a big run exceeds a pipe's buffer, read only at the end.
        proc = subprocess.Popen(cmd, stdout=outf, stderr=err)
        sampler = Sampler(proc.pid)  # the supervisor: deepteams run itself
        deadline = t0 + timeout + 60.0
        while proc.poll() is None and time.monotonic() < deadline:
            sampler.sample(out)
            try:
                proc.wait(timeout=interval)
            except subprocess.TimeoutExpired:
                pass
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=30.0)
        outf.seek(0)
        stdout = outf.read()
        err.seek(0)
        stderr = err.read().decode(errors="replace")
    try:
        summary = json.loads(stdout)
    except ValueError:
        return {"n": n, "error": f"exit {proc.returncode}, no JSON summary", "stderr": stderr[-2000:]}
    segments = sorted(out.glob("run*.mcap"))
    size = sum(p.stat().st_size for p in segments)
    rec = summary.get("recording") or {}
    return {
        "n": n, "steps": steps, "status": summary.get("status"), "exit": proc.returncode,
        "launch_s": summary.get("launch_s"), "steps_per_s": summary.get("steps_per_s"),
        "wall_s": summary.get("wall_s"), "stragglers": summary.get("stragglers"),
        "agents_reporting": summary.get("agents_reporting"),
        "recording": {
            "complete": rec.get("complete"), "written": rec.get("written"),
            "published": rec.get("published"), "missing": rec.get("missing"),
            "senders_unreported": len(rec.get("senders_unreported") or []),
            "segments": len(segments), "bytes": size, "mib": round(size / 2**20, 2),
            "bytes_per_agent_step": round(size / max(n * steps, 1)),
        },
        "memory": sampler.figures(out),
        "run_dir": str(out),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=1000, help="agents (default 1000)")
    ap.add_argument("--steps", type=int, default=5, help="horizon T (default 5)")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    ap.add_argument("--interval", type=float, default=2.0, help="seconds between PSS rounds")
    ap.add_argument("--timeout", type=float, default=600.0, help="the run's --timeout")
    ap.add_argument("extra", nargs="*", help="more arguments for deepteams run (after --)")
    args = ap.parse_args()
    if args.out is None:
        with tempfile.TemporaryDirectory(prefix="bench-scale-") as d:
            res = run(args.n, args.steps, Path(d), args.interval, args.timeout, args.extra)
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        res = run(args.n, args.steps, args.out, args.interval, args.timeout, args.extra)
    print(json.dumps(res), flush=True)
    rec = res.get("recording") or {}
    sys.exit(0 if res.get("status") == "finished" and rec.get("complete") else 1)


if __name__ == "__main__":
    main()
