"""One large ``deepteams run``: launch, stepping, the recording, and memory per agent (PSS).

    .venv/bin/python benchmarks/bench_scale.py [--n 1000] [--steps 5] [--out RUN_DIR]
        [--interval 2] [-- EXTRA deepteams run ARGS ...]

Runs ``deepteams run --n N --steps T --json --no-progress --out RUN_DIR`` as a subprocess and,
while it runs, samples the proportional set size (``Pss:`` of /proc/<pid>/smaps_rollup: shared
pages divided among the processes that share them, so the forked agents' copy-on-write pages
count once in total) of every process in RUN_DIR/pids.json (the supervisor writes it once
every child is forked): the agents, the cloud server, the recorder and the supervisor. A round
of samples reads n + 3 small files; rounds are ``--interval`` seconds apart, so the sampling
costs the run little. Each process's figure is its largest sample.

Prints one JSON object: the run's launch_s, steps_per_s, wall_s and status, the recording
(complete, written, missing, senders_unreported, the size of every MCAP segment in bytes and
per agent), the per-agent PSS (mean, median, max over the agents, in KiB, and the team's total
at the round with the largest total, in MiB) and the server's, recorder's and supervisor's PSS.
A figure, not a timed test: on a shared machine rerun it and compare within one session.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def pss_kib(pid: int) -> int | None:
    """The process's PSS in KiB (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _pids(out: Path) -> dict | None:
    try:
        return json.loads((out / "pids.json").read_text())
    except (OSError, ValueError):
        return None  # not written yet (or being replaced)


class Sampler:
    """The largest PSS seen per process, and the team's largest total over one round."""

    def __init__(self) -> None:
        self.agents: dict[str, int] = {}
        self.roles: dict[str, int] = {}
        self.team_total_kib = 0
        self.rounds = 0
        self.full_rounds = 0  # rounds in which every agent answered

    def sample(self, pids: dict, n: int) -> None:
        total = answered = 0
        for i, pid in pids.get("agents", {}).items():
            v = pss_kib(int(pid))
            if v is None:
                continue
            answered += 1
            total += v
            self.agents[i] = max(self.agents.get(i, 0), v)
        for role in ("server", "recorder", "supervisor"):
            if role in pids and (v := pss_kib(int(pids[role]))) is not None:
                self.roles[role] = max(self.roles.get(role, 0), v)
        self.rounds += 1
        self.full_rounds += answered == n
        self.team_total_kib = max(self.team_total_kib, total)

    def figures(self) -> dict:
        per = sorted(self.agents.values())
        return {
            "agents_sampled": len(per), "rounds": self.rounds, "full_rounds": self.full_rounds,
            "agent_pss_kib_mean": round(statistics.fmean(per)) if per else None,
            "agent_pss_kib_median": round(statistics.median(per)) if per else None,
            "agent_pss_kib_max": per[-1] if per else None,
            "agents_pss_mib_total": round(self.team_total_kib / 1024, 1),
            **{f"{role}_pss_kib": v for role, v in sorted(self.roles.items())},
        }


def run(n: int, steps: int, out: Path, interval: float, timeout: float, extra: list[str]) -> dict:
    exe = Path(sys.executable).with_name("deepteams")
    cmd = [str(exe) if exe.exists() else "deepteams", "run", "--n", str(n), "--steps", str(steps),
           "--json", "--no-progress", "--out", str(out), "--timeout", str(timeout), *extra]
    (out / "pids.json").unlink(missing_ok=True)
    sampler = Sampler()
    t0 = time.monotonic()
    with tempfile.TemporaryFile() as outf, tempfile.TemporaryFile() as err:
        # Files, not pipes: the summary of a big run exceeds a pipe's buffer, read only at the end.
        proc = subprocess.Popen(cmd, stdout=outf, stderr=err)
        deadline = t0 + timeout + 60.0
        while proc.poll() is None and time.monotonic() < deadline:
            pids = _pids(out)
            if pids is not None:
                sampler.sample(pids, n)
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
        "memory": sampler.figures(),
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
