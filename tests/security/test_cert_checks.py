"""The certificates are checked before connecting: another identity's certificate, an expired
or not-yet-valid one, one of another CA, a key that is not the certificate's. The harm without
the check: Zenoh's TLS accepts agent-3's certificate under agent-4's name (the session opens,
every publication is then denied and ``deepteams agent --id 4`` exited 0 saying nothing), and an
expired or foreign certificate ends in Zenoh's generic "Unable to connect ... Timeout!"."""

from __future__ import annotations

import datetime as dt
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from deepteams.agents.cli import main
from deepteams.common.errors import ConfigError
from deepteams.common.runtime.bus import free_endpoint
from deepteams.common.security import check_certs, tls_config, tls_endpoint
from deepteams.common.security.certs import cert_path, key_path

CLI = [sys.executable, "-m", "deepteams.agents.cli"]


@pytest.fixture
def certs(tmp_path: Path) -> Path:
    d = tmp_path / "certs"
    assert main(["certs", str(d), "--n", "5"]) == 0
    return d


def _resign(d: Path, role: str, *, cn: str, start: dt.datetime, end: dt.datetime) -> None:
    """``role``'s certificate again, signed by the run's CA, with this name and validity."""
    ca_key = serialization.load_pem_private_key(key_path(d, "ca").read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate(cert_path(d, "ca").read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end).sign(ca_key, hashes.SHA256()))
    cert_path(d, role).write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    key_path(d, role).write_bytes(pem)


def test_without_the_check_zenoh_opens_a_session_with_another_agents_certificate(certs: Path) -> None:
    """The harm: a client presenting agent-3's certificate as agent-4 is let in by TLS."""
    shutil.copy(cert_path(certs, "agent-3"), cert_path(certs, "agent-4"))
    shutil.copy(key_path(certs, "agent-3"), key_path(certs, "agent-4"))
    code = r"""
import json, sys, zenoh
from deepteams.common.runtime.bus import make_config
ep, block = sys.argv[1], json.loads(sys.argv[2])
router = make_config("router", listen=[ep])
router.insert_json5("transport/link/tls", json.dumps(block["router"]))
client = make_config("client", connect=[ep], connect_timeout_ms=10000)
client.insert_json5("transport/link/tls", json.dumps(block["client"]))
with zenoh.open(router) as r, zenoh.open(client) as c:
    print("OPEN")
"""
    import json

    ep = tls_endpoint(free_endpoint())
    raw = {"router": tls_config(certs, "server"),
           # tls_config would refuse it now: the same block by hand, as a client without the check
           "client": {**tls_config(certs, "agent-0"), "connect_certificate": str(cert_path(certs, "agent-4")),
                      "connect_private_key": str(key_path(certs, "agent-4"))}}
    p = subprocess.run([sys.executable, "-c", code, ep, json.dumps(raw)], capture_output=True, text=True,
                       timeout=60)
    assert p.stdout.strip() == "OPEN", p.stderr[-2000:]


def test_another_identitys_certificate_is_refused_naming_whose_it_is(certs: Path) -> None:
    shutil.copy(cert_path(certs, "agent-3"), cert_path(certs, "agent-4"))
    shutil.copy(key_path(certs, "agent-3"), key_path(certs, "agent-4"))
    with pytest.raises(ConfigError, match="certificate of 'agent-3', expected 'agent-4'"):
        check_certs(certs, "agent-4")
    # The command fails at once (exit 2) instead of connecting and saying nothing.
    p = subprocess.run([*CLI, "agent", "example1", "--id", "4", "--run", "r", "--certs", str(certs),
                        "--connect", tls_endpoint(free_endpoint())],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "agent-3" in p.stderr, (p.returncode, p.stderr[-1000:])


def test_expired_and_not_yet_valid_certificates_say_so(certs: Path) -> None:
    now = dt.datetime.now(dt.UTC)
    _resign(certs, "agent-1", cn="agent-1", start=now - dt.timedelta(days=10), end=now - dt.timedelta(days=1))
    with pytest.raises(ConfigError, match="expired"):
        check_certs(certs, "agent-1")
    _resign(certs, "agent-1", cn="agent-1", start=now + dt.timedelta(days=1), end=now + dt.timedelta(days=9))
    with pytest.raises(ConfigError, match="not valid before.*clock"):
        check_certs(certs, "agent-1")
    _resign(certs, "agent-1", cn="agent-1", start=now - dt.timedelta(hours=1), end=now + dt.timedelta(days=9))
    check_certs(certs, "agent-1")  # the same, valid now: accepted


def test_a_foreign_ca_and_a_mismatched_key_are_refused(certs: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    assert main(["certs", str(other), "--n", "5"]) == 0
    shutil.copy(cert_path(other, "agent-2"), cert_path(certs, "agent-2"))
    with pytest.raises(ConfigError, match="not issued by the CA"):
        check_certs(certs, "agent-2")
    shutil.copy(cert_path(other, "ca"), cert_path(certs, "ca"))  # now the cert fits the CA ...
    with pytest.raises(ConfigError, match="is not the key of"):  # ... but not the key beside it
        check_certs(certs, "agent-2")
    for role in ("agent-0", "server", "recorder"):  # and the run's own certificates are fine
        with pytest.raises(ConfigError, match="not issued by the CA"):
            check_certs(certs, role)  # (their CA was replaced above)
