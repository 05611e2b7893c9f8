"""Shared fixtures. Tests mirror the package: tests/common tests deepteams.common, etc."""

from __future__ import annotations

import os

# Agents and tests must not fight over BLAS threads on a 2-core machine.
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

# System-test helpers live beside the tests that use them (importlib mode has no packages).
sys.path.insert(0, str(Path(__file__).parent / "agents"))


# ----------------------------------------------------------------------------- prerequisites
# Two kinds of test need more than the venv: the Foxglove conformance tests (Node.js >= 18 and
# npm) and the two-host test (root and iproute2's `ip netns`). Rather than fail in mid-suite,
# a run that collects them stops before the first test with one message naming what is missing.

import os as _os  # noqa: E402
import shutil as _shutil  # noqa: E402
import subprocess as _subprocess  # noqa: E402

import pytest  # noqa: E402

NODE_MAJOR = 18


def _node_problem() -> str | None:
    node, npm = _shutil.which("node"), _shutil.which("npm")
    if node is None or npm is None:
        return f"Node.js >= {NODE_MAJOR} with npm on PATH (missing: " \
               + ", ".join(n for n, p in (("node", node), ("npm", npm)) if p is None) + ")"
    try:
        out = _subprocess.run([node, "--version"], capture_output=True, text=True, timeout=30).stdout
        major = int(out.strip().lstrip("v").split(".")[0])
    except (OSError, ValueError, _subprocess.SubprocessError):
        return f"Node.js >= {NODE_MAJOR} (`node --version` did not answer)"
    return None if major >= NODE_MAJOR else f"Node.js >= {NODE_MAJOR} (found {out.strip()})"


def _netns_problem() -> str | None:
    missing = []
    if _os.geteuid() != 0:
        missing.append("root")
    ip = _shutil.which("ip")
    if ip is None:
        missing.append("iproute2's `ip`")
    elif _subprocess.run([ip, "netns", "list"], capture_output=True, timeout=30).returncode != 0:
        missing.append("`ip netns` (network namespaces)")
    return f"root and iproute2's `ip netns` (missing: {', '.join(missing)})" if missing else None


def _needs(item: pytest.Item) -> str | None:
    if item.path.name.startswith(("test_two_hosts", "test_three_hosts")):  # network namespaces
        return "netns"
    if "node" in getattr(item, "fixturenames", ()) and item.path.name == "test_foxglove_node.py":
        return "node"
    return None


@pytest.hookimpl(trylast=True)  # after -k, -m and --deselect: only the tests that will run
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config,
                                  items: list[pytest.Item]) -> None:
    """Stop before the first test when a collected test lacks what it needs; with xdist, the
    tests that start real processes all go to one worker, one at a time (``--dist loadgroup``)."""
    wanted: dict[str, list[str]] = {}
    for item in items:
        if item.get_closest_marker("processes") is not None:
            # Runs of many processes wait on leases, kills and cut links by design: two at once
            # on 2 cores turned a 8 s consensus run into 56 s and starved another run's agents
            # (1 of 5 full runs); the rest of the suite runs beside them on the other worker.
            item.add_marker(pytest.mark.xdist_group("processes"))
        need = _needs(item)
        if need is not None:
            wanted.setdefault(need, []).append(item.nodeid)
    checks = {"node": _node_problem, "netns": _netns_problem}
    problems = [(need, checks[need]()) for need in sorted(wanted)]
    problems = [(need, text) for need, text in problems if text]
    if problems:
        lines = [f"  {text}: needed by {len(wanted[need])} test(s), e.g. {wanted[need][0]}"
                 for need, text in problems]
        # A usage error (exit code 4), not pytest.exit: an xdist worker's UsageError reaches
        # the controller with its message, which then stops the run saying it.
        raise pytest.UsageError("the test suite needs what this machine lacks:\n" + "\n".join(lines)
                                + "\n.ci/run installs what it can (Node.js and npm, iproute2); or "
                                  "deselect those tests explicitly (--deselect PATH)")
