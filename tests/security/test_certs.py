"""``deepteams certs`` and the configuration blocks of common/security/acl.py, read back as written."""

from __future__ import annotations

import ipaddress
import json
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from deepteams.agents.cli import main
from deepteams.common.errors import ConfigError
from deepteams.common.security import (
    apply_access_control,
    apply_tls,
    peer_access_control,
    router_access_control,
    tls_config,
    tls_endpoint,
)

N = 3
HOSTS = ["10.77.0.1", "swarm-server.example", "fd00::7"]
ROLES = ["server", "recorder", *(f"agent-{i}" for i in range(N))]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs") / "run"
    args = ["certs", str(d), "--n", str(N)]
    for h in HOSTS:
        args += ["--host", h]
    assert main(args) == 0
    return d


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_every_file_is_there_and_keys_are_private(certs) -> None:
    expected = {f"{r}.{ext}" for r in ["ca", *ROLES] for ext in ("pem", "key")}
    assert {p.name for p in certs.iterdir()} == expected
    for p in certs.iterdir():
        mode = stat.S_IMODE(p.stat().st_mode)
        if p.suffix == ".key":
            assert mode == 0o600, p.name
        else:
            assert not mode & 0o022, p.name  # certificates are public, but nobody else writes them


def test_ca_is_a_v3_p256_authority(certs) -> None:
    ca = _cert(certs / "ca.pem")
    assert ca.version == x509.Version.v3
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)
    assert ca.public_key().curve.name == "secp256r1"
    ca.verify_directly_issued_by(ca)


@pytest.mark.parametrize("role", ROLES)
def test_role_certificate(certs, role: str) -> None:
    ca = _cert(certs / "ca.pem")
    cert = _cert(certs / f"{role}.pem")
    assert cert.version == x509.Version.v3  # Zenoh's TLS refuses v1
    assert [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == [role]
    cert.verify_directly_issued_by(ca)
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "swarm-server.example"}
    assert set(san.get_values_for_type(x509.IPAddress)) == {
        ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.77.0.1"),
        ipaddress.ip_address("fd00::7")}
    key = serialization.load_pem_private_key((certs / f"{role}.key").read_bytes(), password=None)
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    assert key.public_key() == cert.public_key()
    assert cert.not_valid_before_utc < cert.not_valid_after_utc


def test_each_run_has_its_own_ca(certs, tmp_path) -> None:
    assert main(["certs", str(tmp_path / "other"), "--n", "1"]) == 0
    other = _cert(tmp_path / "other" / "ca.pem")
    assert other.public_key() != _cert(certs / "ca.pem").public_key()


@pytest.mark.parametrize(("argv", "option"), [
    (["--n", "0"], "--n"),
    (["--n", "-2"], "--n"),
    (["--n", "2", "--host", "two words"], "--host"),
    (["--n", "2", "--host", "tcp/10.0.0.1:7447"], "--host"),
    (["--n", "2", "--host", ""], "--host"),
    (["--n", str(10**11)], "--n"),  # the disk it would fill (it ran for days, a file at a time)
])
def test_bad_options_exit_2_naming_the_option(tmp_path, capsys, argv, option) -> None:
    d = tmp_path / "c"
    assert main(["certs", str(d), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"deepteams certs: {option}:"), err
    assert not d.exists() or not any(d.iterdir())  # nothing written


def test_existing_files_are_never_overwritten(certs, capsys) -> None:
    before = (certs / "ca.key").read_bytes()
    assert main(["certs", str(certs), "--n", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deepteams certs: DIR:") and "ca.pem" in err[0]
    assert (certs / "ca.key").read_bytes() == before


def test_unwritable_dir_exits_2(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["certs", str(blocker / "sub"), "--n", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deepteams certs: DIR:"), err


def test_missing_n_is_an_argparse_error(tmp_path) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["certs", str(tmp_path / "c")])
    assert exc.value.code == 2


# --- configuration blocks -------------------------------------------------------------------

def test_tls_block_points_at_the_roles_files(certs) -> None:
    block = tls_config(certs, "agent-2")
    assert block["root_ca_certificate"] == str((certs / "ca.pem").resolve())
    assert block["listen_certificate"] == block["connect_certificate"] == str(
        (certs / "agent-2.pem").resolve())
    assert block["listen_private_key"] == block["connect_private_key"] == str(
        (certs / "agent-2.key").resolve())
    assert block["enable_mtls"] is True and block["verify_name_on_connect"] is True
    conf: dict = {}
    apply_tls(conf, certs, "agent-2")
    assert conf["transport"]["link"]["tls"] == block


def test_tls_block_for_a_missing_role_names_certs(certs) -> None:
    with pytest.raises(ConfigError, match="--certs"):
        tls_config(certs, f"agent-{N}")


def _check_ids(acl: dict) -> None:
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rule_ids = [r["id"] for r in acl["rules"]]
    subject_ids = [s["id"] for s in acl["subjects"]]
    assert len(set(rule_ids)) == len(rule_ids) and len(set(subject_ids)) == len(subject_ids)
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(rule_ids) and set(p["subjects"]) <= set(subject_ids)
    for r in acl["rules"]:
        assert r["permission"] == "allow" and r["key_exprs"] and r["flows"] in (["ingress"], ["egress"])
    json.dumps(acl)  # JSON-able, so insert_json5 takes it


def _allowed(acl: dict, cn: str, flow: str, message: str) -> set[str]:
    subjects = {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}
    rules = {r for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    return {k for r in acl["rules"] if r["id"] in rules and flow in r["flows"]
            and message in r["messages"] for k in r["key_exprs"]}


def test_router_acl_gives_each_role_only_its_keys() -> None:
    acl = router_access_control("r7", 4)
    _check_ids(acl)
    root = "deepteams/r7"
    assert _allowed(acl, "agent-2", "ingress", "put") == {f"{root}/agent/2/**"}
    assert _allowed(acl, "agent-2", "ingress", "liveliness_token") == {f"{root}/alive/2"}
    assert _allowed(acl, "agent-2", "ingress", "declare_subscriber") == {f"{root}/cloud/**",
                                                                        f"{root}/ctl/**"}
    assert _allowed(acl, "agent-2", "egress", "put") == {f"{root}/cloud/**", f"{root}/ctl/**"}
    assert _allowed(acl, "agent-2", "ingress", "query") == set()
    assert _allowed(acl, "server", "ingress", "put") == {f"{root}/cloud/**", f"{root}/ctl/**",
                                                         f"{root}/event/**"}
    assert _allowed(acl, "recorder", "ingress", "declare_subscriber") == {f"{root}/**"}
    assert _allowed(acl, "recorder", "ingress", "put") == set()  # the recorder publishes nothing
    # every agent learns of the subscriptions to its keys (write-side filtering needs them)
    assert _allowed(acl, "agent-2", "egress", "declare_subscriber") == {f"{root}/**"}
    assert _allowed(acl, "agent-4", "ingress", "put") == set()  # n = 4: ids 0..3
    with pytest.raises(ConfigError):
        router_access_control("r7", 0)
    with pytest.raises(ValueError):
        router_access_control("a/b", 2)  # a run id with a slash would widen every rule


def test_peer_acl_admits_neighbour_j_only_on_its_keys() -> None:
    acl = peer_access_control("r7", 2, [1, 3, 2])
    _check_ids(acl)
    root = "deepteams/r7"
    assert _allowed(acl, "agent-1", "ingress", "put") == {f"{root}/agent/1/**"}
    assert _allowed(acl, "agent-3", "ingress", "put") == {f"{root}/agent/3/**"}
    assert _allowed(acl, "agent-1", "egress", "put") == {f"{root}/agent/2/**"}
    assert _allowed(acl, "agent-0", "ingress", "put") == set()  # not a neighbour
    assert _allowed(acl, "agent-2", "ingress", "put") == set()  # itself: no link to itself


def test_apply_access_control_into_a_zenoh_config() -> None:
    import zenoh

    conf = zenoh.Config()
    apply_access_control(conf, router_access_control("r7", 2))
    got = json.loads(conf.get_json("access_control"))
    assert got["default_permission"] == "deny" and got["enabled"] is True
    assert len(got["subjects"]) == 4


def test_tls_endpoint() -> None:
    assert tls_endpoint("tcp/10.0.0.1:7447") == "tls/10.0.0.1:7447"
    assert tls_endpoint("tls/10.0.0.1:7447") == "tls/10.0.0.1:7447"
    with pytest.raises(ConfigError, match="--listen"):
        tls_endpoint("udp/10.0.0.1:7447")
