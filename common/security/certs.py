"""Certificates for secure runs: one CA and one identity per role (``deepteams certs``).

Files written into ``DIR``: ``ca.pem``/``ca.key`` (the run's own certificate authority),
``server``, ``recorder`` and ``agent-<i>`` for ``i`` in ``0..n-1``, each as ``NAME.pem`` (the
certificate) and ``NAME.key`` (its private key, PKCS#8 PEM, mode 0600). The common name of each
certificate is its role name; the Zenoh router's access control matches on it.

Every certificate is X.509 v3 with ECDSA P-256 keys (cheap handshakes). Leaf certificates carry
subjectAltName (``localhost``, ``127.0.0.1`` and every ``--host``) and extendedKeyUsage serverAuth
and clientAuth, because every process may both listen and connect (Zenoh's TLS stack refuses a
v1 certificate and one without these extensions). Existing files are never overwritten: a CA key
that other machines already trust is not replaced by accident.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path

from deepteams.common.errors import ConfigError

__all__ = ["CA", "SERVER", "RECORDER", "agent_role", "group_role", "parse_groups", "roles", "cert_path",
           "key_path",
           "generate", "DEFAULT_DAYS", "add_subcommand"]

CA = "ca"
SERVER = "server"
RECORDER = "recorder"
DEFAULT_DAYS = 365
DEFAULT_SANS = ("localhost", "127.0.0.1")


def agent_role(i: int) -> str:
    """The role name (and certificate common name) of agent ``i``."""
    return f"agent-{int(i)}"


def group_role(a: int, b: int) -> str:
    """The role of the batched group of agents a..b (agents/batch.py): one process, one identity."""
    return f"group-{int(a)}-{int(b)}"


def parse_groups(spec: str, n: int, option: str = "--groups") -> list[tuple[int, int]]:
    """``"0-9,10-19"``: the groups a..b of a run of n agents (disjoint ranges of ids).

    >>> parse_groups("0-9,10-19", 20)
    [(0, 9), (10, 19)]
    """
    out: list[tuple[int, int]] = []
    for item in (s.strip() for s in str(spec).split(",")):
        a, dash, b = item.partition("-")
        if not dash or not a.isdigit() or not b.isdigit():
            raise ConfigError(option, f"{item!r}: expected a range a-b of agent ids, like 0-9")
        lo, hi = int(a), int(b)
        if not lo <= hi < n:
            raise ConfigError(option, f"{item}: a group is a range a-b with a <= b of ids 0..{n - 1}")
        out.append((lo, hi))
    out.sort()
    for (_, b1), (a2, _) in zip(out, out[1:], strict=False):
        if a2 <= b1:
            raise ConfigError(option, f"groups overlap at agent {a2}")
    return out


def roles(n: int, groups: Sequence[tuple[int, int]] = ()) -> list[str]:
    """Every identity of a run of ``n`` agents (and its batched ``groups``), in the order the
    files are written."""
    return [SERVER, RECORDER, *(agent_role(i) for i in range(n)), *(group_role(a, b) for a, b in groups)]


def cert_path(certs_dir: str | Path, role: str) -> Path:
    return Path(certs_dir) / f"{role}.pem"


def key_path(certs_dir: str | Path, role: str) -> Path:
    return Path(certs_dir) / f"{role}.key"


def _san_entries(hosts: Iterable[str]):
    from cryptography import x509

    names: list = []
    seen: set[str] = set()
    for raw in (*DEFAULT_SANS, *hosts):
        host = raw.strip()
        if host.lower() in seen:
            continue
        seen.add(host.lower())
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
            continue
        except ValueError:
            pass
        labels = host.rstrip(".").split(".")
        if not host or len(host) > 253 or not all(
                0 < len(label) <= 63 and all(c.isascii() and (c.isalnum() or c in "-_*") for c in label)
                for label in labels):
            raise ConfigError("--host", f"expected a host name or an IP address, found {raw!r}")
        names.append(x509.DNSName(host))
    return names


def _write(path: Path, data: bytes, mode: int) -> None:
    # O_EXCL: never replace a file; the mode applies at creation (umask may only narrow it).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, mode)


FILE_BYTES = 1024
"""What one certificate or key file takes on disk at least (PEM about 600-800 bytes; a file
takes a block of the file system, whichever is larger, counted up to FILE_BLOCK_MAX: network
file systems report their transfer size, 1 MiB and more, which small files do not take)."""
FILE_BLOCK_MAX = 16384


def _check_room(directory: Path, count: int) -> None:
    """ConfigError naming --n when ``count`` certificates and keys would need more than half of
    the free space where ``directory`` is (before: --n 10^8 ran for hours, writing 2 x 10^8
    files, about 1.3 ms of CPU each)."""
    probe = directory
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        usage = shutil.disk_usage(probe)
        block = os.statvfs(probe).f_frsize
    except OSError:
        return  # the directory's own check says what is wrong with it
    need = 2 * count * min(max(FILE_BYTES, block), FILE_BLOCK_MAX)
    if need > usage.free / 2:
        raise ConfigError("--n", f"{count} certificates, with their keys, would need about "
                                 f"{need / 2**30:.3g} GiB in {directory}; its file system has "
                                 f"{usage.free / 2**30:.3g} GiB free (at most half of it is used)")


def generate(certs_dir: str | Path, n: int, hosts: Sequence[str] = (), *,
             days: int = DEFAULT_DAYS, groups: Sequence[tuple[int, int]] = ()) -> list[Path]:
    """Write the CA and the certificates of every role; return the paths written.

    Raises ConfigError naming ``--n``, ``--host`` or ``DIR`` on bad input (nothing is written then).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError("--n", f"expected a number of agents >= 1, found {n!r}")
    if days < 1:
        raise ConfigError("--days", f"expected a validity >= 1 day, found {days}")
    sans = _san_entries(hosts)
    directory = Path(certs_dir)
    _check_room(directory, 3 + n + len(groups))
    names = [CA, *roles(n, groups)]
    targets = [p for r in names for p in (cert_path(directory, r), key_path(directory, r))]
    existing = [p.name for p in targets if p.exists() or p.is_symlink()]
    if existing:
        raise ConfigError("DIR", f"{directory} already holds {', '.join(existing[:3])}"
                                 f"{' ...' if len(existing) > 3 else ''}; remove them or pick "
                                 "another directory (certificates are never overwritten)")
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not directory.is_dir():
            raise NotADirectoryError(str(directory))
        if not os.access(directory, os.W_OK | os.X_OK):
            raise PermissionError(f"cannot write into {directory}")
    except OSError as exc:
        raise ConfigError("DIR", f"cannot create or write {directory}: {exc}") from None

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = dt.datetime.now(dt.UTC)
    not_before = now - dt.timedelta(hours=1)  # tolerate clocks slightly behind across hosts
    not_after = now + dt.timedelta(days=days)

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "deepteams"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name("deepteams CA")
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before).not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    written: list[Path] = []
    try:
        _write(cert_path(directory, CA), ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
        written.append(cert_path(directory, CA))
        _write(key_path(directory, CA), pem_key(ca_key), 0o600)
        written.append(key_path(directory, CA))
        aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
        for role in roles(n, groups):
            key = ec.generate_private_key(ec.SECP256R1())
            cert = (
                x509.CertificateBuilder()
                .subject_name(name(role)).issuer_name(ca_name)
                .public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(not_before).not_valid_after(not_after)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                             key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, key_cert_sign=False,
                                             crl_sign=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                               critical=False)
                .add_extension(aki, critical=False)
                .sign(ca_key, hashes.SHA256())
            )
            _write(cert_path(directory, role), cert.public_bytes(serialization.Encoding.PEM), 0o644)
            written.append(cert_path(directory, role))
            _write(key_path(directory, role), pem_key(key), 0o600)
            written.append(key_path(directory, role))
    except OSError as exc:
        raise ConfigError("DIR", f"cannot write into {directory}: {exc}") from None
    return written


def cli_groups(args) -> list[tuple[int, int]]:
    """The batched groups of ``--groups SPEC`` or ``--agents-per-process K`` (K > 1: the
    consecutive groups of ``deepteams run``), for the commands that take them."""
    spec, per = getattr(args, "groups", None), getattr(args, "agents_per_process", None)
    per = 1 if per is None else per
    if spec and per > 1:
        raise ConfigError("--groups", "give --groups or --agents-per-process, not both")
    if spec:
        return parse_groups(spec, args.n)
    if per < 1:
        raise ConfigError("--agents-per-process", f"expected an integer >= 1, found {per}")
    if per == 1:
        return []
    return [(s, min(s + per, args.n) - 1) for s in range(0, args.n, per)]


def cmd_certs(args) -> int:
    groups = cli_groups(args)
    written = generate(args.dir, args.n, args.host or (), groups=groups)
    hosts = ", ".join((*DEFAULT_SANS, *(args.host or ())))
    more = f", {len(groups)} groups" if groups else ""
    print(f"wrote a CA and {len(written) // 2 - 1} certificates (server, recorder, agent-0.."
          f"agent-{args.n - 1}{more}; names {hosts}) to {args.dir}")
    return 0


def add_subcommand(sub) -> None:
    """Register ``deepteams certs DIR --n N [--host HOST ...]``."""
    p = sub.add_parser(
        "certs", help="make a CA and one certificate per role for secure runs (mutual TLS)",
        description="Write DIR/ca.pem, ca.key and NAME.pem, NAME.key for NAME in server, "
                    "recorder, agent-0 .. agent-(N-1): X.509 v3, ECDSA P-256, common name = NAME, "
                    "subjectAltNames localhost, 127.0.0.1 and every --host. Keys are mode 0600; "
                    "existing files are never overwritten.",
    )
    p.add_argument("dir", metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--n", type=int, required=True, help="number of agents (one certificate each)")
    p.add_argument("--agents-per-process", type=int, default=1, metavar="K",
                   help="also one certificate group-A-B per batched group of K consecutive agents "
                        "(as deepteams run --agents-per-process K groups them)")
    p.add_argument("--groups", metavar="SPEC",
                   help="also one certificate per batched group of SPEC: ranges a-b, like 0-9,10-19 "
                        "(the groups of each host's deepteams agent --ids ... --agents-per-process K)")
    p.add_argument("--host", action="append", metavar="HOST",
                   help="a further host name or IP address the certificates are valid for "
                        "(repeatable; the machines that listen, e.g. the server's address)")
    p.set_defaults(func=cmd_certs)
