"""Three hosts in network namespaces: a cloud host C linked to hosts A and B, each by its own
veth pair, both ends rate-limited by ``tbf`` (this kernel has no netem), and a cut of one link
(``ip link set DEV down`` / ``up``) for partition tests.

The namespaces are made and removed by :func:`star` (a context manager: removed also when the
test fails). :func:`unavailable` says why ``ip netns`` cannot be used here (no iproute2, not
root, no namespaces), so that a test can skip saying so. Commands run inside a namespace with
:class:`Host` (tests/security/test_two_hosts.py), certificates per host with ``_host_certs``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass

RATE = "20mbit"
TBF = ["rate", RATE, "burst", "32kbit", "latency", "400ms"]


def unavailable() -> str | None:
    """Why this machine cannot make network namespaces for a test (None: it can)."""
    ip = shutil.which("ip")
    if ip is None or shutil.which("tc") is None:
        return "iproute2's `ip` and `tc` are not installed"
    name = f"dt-probe-{os.getpid()}"
    made = subprocess.run([ip, "netns", "add", name], capture_output=True, text=True, timeout=30)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip() or made.returncode} (needs root)"
    subprocess.run([ip, "netns", "del", name], capture_output=True, timeout=30)
    return None


def ip(*args: str) -> None:
    """``ip ARGS``, raising with its stderr when it fails."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        raise RuntimeError(f"`ip {' '.join(args)}` failed ({done.returncode}): {done.stderr.strip()}")


def tc(ns: str, *args: str) -> None:
    """``tc ARGS`` inside namespace ``ns``, raising with its stderr when it fails."""
    done = subprocess.run(["ip", "netns", "exec", ns, "tc", *args], capture_output=True, text=True,
                          timeout=30)
    if done.returncode != 0:
        raise RuntimeError(f"`tc {' '.join(args)}` in {ns} failed ({done.returncode}): {done.stderr.strip()}")


@dataclass
class Link:
    """One host's link to C: ``dev`` in namespace ``ns`` (the host's end), ``peer`` in C's."""

    ns: str
    dev: str
    peer: str
    addr: str  # the host's address
    cloud: str  # C's address on this link: where the host's processes connect

    def down(self) -> float:
        """Cut the link (the host's end down, which takes C's end's carrier too); the time."""
        ip("-n", self.ns, "link", "set", self.dev, "down")
        return time.monotonic()

    def up(self) -> float:
        ip("-n", self.ns, "link", "set", self.dev, "up")
        return time.monotonic()


@dataclass
class Star:
    cloud: str  # namespace names
    a: str
    b: str
    link_a: Link
    link_b: Link


@contextlib.contextmanager
def star(tag: str = "") -> Iterator[Star]:
    """Namespaces C, A, B; A is 10.78.1.2 and reaches C at 10.78.1.1, B is 10.78.2.2 and
    reaches C at 10.78.2.1; every veth end has a ``tbf`` of 20 Mbit/s on its egress."""
    pid = os.getpid() % 100000
    c, a, b = f"dt-c{tag}-{pid}", f"dt-a{tag}-{pid}", f"dt-b{tag}-{pid}"
    made: list[str] = []
    try:
        for ns in (c, a, b):
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        links = []
        for host, net, letter in ((a, 1, "a"), (b, 2, "b")):
            dev, peer = f"dt{letter}{tag}{pid}", f"dc{letter}{tag}{pid}"
            # Created right inside the namespaces: no name is ever taken in the root namespace.
            ip("link", "add", dev, "netns", host, "type", "veth", "peer", "name", peer, "netns", c)
            for ns, d, addr in ((host, dev, f"10.78.{net}.2"), (c, peer, f"10.78.{net}.1")):
                ip("-n", ns, "addr", "add", f"{addr}/24", "dev", d)
                ip("-n", ns, "link", "set", d, "up")
                tc(ns, "qdisc", "add", "dev", d, "root", "tbf", *TBF)
            links.append(Link(host, dev, peer, f"10.78.{net}.2", f"10.78.{net}.1"))
        yield Star(c, a, b, links[0], links[1])
    finally:
        for ns in reversed(made):  # deleting a namespace removes its veth ends (and the pairs)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def qdisc(ns: str, dev: str) -> str:
    """``tc qdisc show`` of a device (to check the rate limit is in place)."""
    return subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "show", "dev", dev],
                          capture_output=True, text=True, timeout=30).stdout
