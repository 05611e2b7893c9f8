"""A launcher of ``deepteams`` commands for the tests, as ``deepteams study`` runs its real runs
(agents/study.py, ``_launcher``): one interpreter that has imported ``deepteams run``'s modules
once forks a fresh process per command, which runs the command as ``python -m
deepteams.agents.cli ARGV`` would (its ``__main__``, through runpy), in a session of its own, with
the test's environment and working directory and its output in files.

It never opens a Zenoh session (a fork of a process running Zenoh's threads would hang), so every
fork is as clean as a new interpreter, without its ~0.7 s of start-up and imports.

Protocol, one JSON line per command on stdin: ``{"argv", "env", "cwd", "dir"}``; it answers
``started PID`` once forked and ``exited PID CODE`` once the command's process has ended (CODE as
``Popen.returncode``: negative for a signal). It ends when stdin closes.
"""

from __future__ import annotations

import json
import os
import runpy
import sys

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")  # as the deepteams command: many processes, few cores

from deepteams.agents.study import PRELOAD  # noqa: E402

for module in [*PRELOAD, "deepteams.agents.agent", "deepteams.broker.server",
               "deepteams.broker.recording.loop", "deepteams.broker.analysis"]:
    __import__(module)
# The command module itself runs as ``__main__`` in each fork, as under ``python -m`` (preloaded
# under its own name too, runpy would warn of it on stderr).
sys.modules.pop("deepteams.agents.cli", None)


def _child(job: dict, answers: int) -> None:
    """In the fork: the command, as its own interpreter would run it; never returns."""
    os.close(answers)
    os.setsid()
    os.chdir(job["cwd"])
    os.environ.clear()
    os.environ.update(job["env"])
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    for fd, name in ((1, "stdout"), (2, "stderr")):
        f = os.open(os.path.join(job["dir"], name), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    sys.stdin = open(os.devnull)  # noqa: SIM115 - the process's stdin until it exits
    sys.argv = ["deepteams", *job["argv"]]
    # The command's sys.exit(main()) ends this process as it would end the interpreter (its
    # exit code, atexit handlers, an uncaught exception's traceback on stderr and code 1).
    runpy.run_module("deepteams.agents.cli", run_name="__main__", alter_sys=True)
    sys.exit(0)


def main() -> None:
    answers = os.dup(1)
    for line in sys.stdin:
        job = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(job, answers)
        os.write(answers, f"started {pid}\n".encode())
        _, status = os.waitpid(pid, 0)
        os.write(answers, f"exited {pid} {os.waitstatus_to_exitcode(status)}\n".encode())


if __name__ == "__main__":
    main()
