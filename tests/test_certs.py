"""The fleet's certificates (experiments/fleet/certs.py), parsed back with ``cryptography``."""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import os
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store

from common.session import TlsFiles
from experiments.fleet import certs
from experiments.cli import main as cli_main


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet") / "certs"
    certs.init_ca(d)
    certs.issue(d, ["uav_0"])
    certs.issue(d, ["router"], hosts=("10.1.2.3", "ground.example"))
    return d


def test_fleet_names_are_the_agents_and_the_fleet_nodes():
    assert certs.FLEET_NODES == ("world", "operator", "recorder", "launcher", "router")
    assert certs.fleet_names(["uav_0", "uav_1"]) == ["uav_0", "uav_1", *certs.FLEET_NODES]
    with pytest.raises(certs.CertError, match="world"):
        certs.fleet_names(["uav_0", "world"])


def test_the_ca_is_a_p256_ca_that_signs_certificates_only(fleet):
    ca = _cert(fleet / "ca.pem")
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey) and ca.public_key().curve.name == "secp256r1"
    assert ca.subject == ca.issuer
    ca.verify_directly_issued_by(ca)
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and bc.value.ca
    ku = ca.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ku.key_cert_sign and ku.crl_sign and not ku.digital_signature
    key = serialization.load_pem_private_key((fleet / "ca.key").read_bytes(), password=None)
    assert key.public_key() == ca.public_key()
    assert ca.not_valid_after_utc - ca.not_valid_before_utc >= dt.timedelta(days=365)


def test_a_leaf_names_its_node_and_carries_what_zenoh_mtls_needs(fleet):
    ca, leaf = _cert(fleet / "ca.pem"), _cert(fleet / "uav_0.pem")
    assert [a.value for a in leaf.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == ["uav_0"]
    assert leaf.issuer == ca.subject
    leaf.verify_directly_issued_by(ca)
    assert leaf.public_key().curve.name == "secp256r1"
    assert not leaf.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    ku = leaf.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ku.digital_signature and ku.key_agreement and not ku.key_cert_sign
    key = serialization.load_pem_private_key((fleet / "uav_0.key").read_bytes(), password=None)
    assert key.public_key() == leaf.public_key()


def test_a_node_connects_only_and_a_router_listens_at_its_host_names(fleet):
    node, router = _cert(fleet / "uav_0.pem"), _cert(fleet / "router.pem")
    assert list(node.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
        ExtendedKeyUsageOID.CLIENT_AUTH]
    with pytest.raises(x509.ExtensionNotFound):
        node.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    eku = router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1"),
                                                       ipaddress.ip_address("10.1.2.3")]
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "ground.example"]
    assert certs.profile_of(node) == ("node", [])
    assert certs.profile_of(router) == ("router", ["127.0.0.1", "10.1.2.3", "localhost", "ground.example"])


def test_the_chain_verifies_for_a_client_and_for_a_server_at_every_san(fleet):
    store = Store([_cert(fleet / "ca.pem")])
    leaf = _cert(fleet / "router.pem")
    client = PolicyBuilder().store(store).build_client_verifier().verify(leaf, [])
    assert client.chain[0] == leaf
    for name in (x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost"),
                 x509.IPAddress(ipaddress.ip_address("10.1.2.3")), x509.DNSName("ground.example")):
        chain = PolicyBuilder().store(store).build_server_verifier(name).verify(leaf, [])
        assert chain[0] == leaf
    with pytest.raises(Exception):
        PolicyBuilder().store(store).build_server_verifier(x509.DNSName("elsewhere.example")).verify(leaf, [])
    other = fleet.parent / "other-ca"
    certs.init_ca(other)
    with pytest.raises(Exception):
        PolicyBuilder().store(Store([_cert(other / "ca.pem")])).build_client_verifier().verify(leaf, [])
    # a node's certificate verifies as no server's, at any name (as a client's it needs a SAN
    # for cryptography's verifier, not for Zenoh's: tests/test_secure.py connects with it)
    node = _cert(fleet / "uav_0.pem")
    for name in (x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")):
        with pytest.raises(Exception):
            PolicyBuilder().store(store).build_server_verifier(name).verify(node, [])


def test_the_router_profile_is_asked_for_by_name_or_explicitly(tmp_path):
    d = tmp_path / "certs"
    certs.init_ca(d)
    certs.issue(d, ["router", "world"])
    assert certs.profile_of(_cert(d / "router.pem")) == ("router", ["127.0.0.1", "localhost"])
    assert certs.profile_of(_cert(d / "world.pem"))[0] == "node"
    certs.issue(d, ["uav_5"], server=True, hosts=["uav5.example"])  # a peer that listens
    assert certs.profile_of(_cert(d / "uav_5.pem")) == ("router", ["127.0.0.1", "localhost", "uav5.example"])
    certs.issue(d, ["router_b"], server=False)
    assert certs.profile_of(_cert(d / "router_b.pem"))[0] == "node"
    # host names for a node certificate would name nothing: refused, and nothing written
    with pytest.raises(certs.CertError, match=r"uav_6.*node profile.*--router"):
        certs.issue(d, ["router_c", "uav_6"], hosts=["10.0.0.1"])
    assert not (d / "router_c.pem").exists() and not (d / "uav_6.pem").exists()
    # check: the name "router" must have the router profile; another name either, unless asked
    certs.issue(d, ["router"], server=False, overwrite=True)
    problems = certs.check_tls_files(certs.tls_files(d, "router"), name="router")
    assert len(problems) == 1 and "not a router certificate" in problems[0] and "--router" in problems[0], problems
    assert certs.check_tls_files(certs.tls_files(d, "uav_5"), name="uav_5") == []
    assert certs.check_tls_files(certs.tls_files(d, "uav_5"), profile="router") == []
    assert "could serve as the router" in certs.check_tls_files(certs.tls_files(d, "uav_5"), profile="node")[0]


def test_keys_are_0600_and_the_directory_0700_even_under_a_permissive_umask(tmp_path):
    old = os.umask(0)
    try:
        d = tmp_path / "a" / "certs"
        certs.init_ca(d, days=30)
        written = certs.issue(d, ["uav_1", "world"], days=30)
    finally:
        os.umask(old)
    assert written == [d / "uav_1.pem", d / "uav_1.key", d / "world.pem", d / "world.key"]
    assert _mode(d) == 0o700
    for key in ("ca.key", "uav_1.key", "world.key"):
        assert _mode(d / key) == 0o600, key
    for pem in ("ca.pem", "uav_1.pem", "world.pem"):
        assert _mode(d / pem) & 0o022 == 0 and _mode(d / pem) & 0o400, pem
    leaf = _cert(d / "world.pem")
    assert dt.timedelta(days=30) <= leaf.not_valid_after_utc - leaf.not_valid_before_utc <= dt.timedelta(days=31)


def test_existing_files_are_never_overwritten_unless_asked(tmp_path):
    d = tmp_path / "certs"
    certs.init_ca(d)
    ca_before = (d / "ca.pem").read_bytes()
    with pytest.raises(certs.CertError, match="ca.pem"):
        certs.init_ca(d)
    certs.issue(d, ["uav_0"])
    before = (d / "uav_0.key").read_bytes()
    with pytest.raises(certs.CertError, match="uav_0"):
        certs.issue(d, ["uav_1", "uav_0"])
    assert not (d / "uav_1.pem").exists(), "nothing is written when one name is in the way"
    assert (d / "uav_0.key").read_bytes() == before and (d / "ca.pem").read_bytes() == ca_before
    certs.issue(d, ["uav_0"], overwrite=True)
    assert (d / "uav_0.key").read_bytes() != before
    assert _mode(d / "uav_0.key") == 0o600
    assert certs.check_tls_files(certs.tls_files(d, "uav_0"), name="uav_0") == []
    assert sorted(p.name for p in d.iterdir()) == ["ca.key", "ca.pem", "uav_0.key", "uav_0.pem"]


@pytest.mark.parametrize("name", ["", "uav/1", "uav*", "ca", "a b", "x" * 129, 7])
def test_a_bad_node_name_is_refused_by_name(tmp_path, name):
    d = tmp_path / "certs"
    certs.init_ca(d)
    with pytest.raises(certs.CertError, match="node name"):
        certs.issue(d, ["uav_0", name])
    assert not (d / "uav_0.pem").exists()
    with pytest.raises(certs.CertError, match="node name"):
        certs.tls_files(d, name)


@pytest.mark.parametrize("bad, match", [({"days": 0}, "days"), ({"days": 1.5}, "days"),
                                        ({"hosts": ("not a host!",)}, "'not a host!'"),
                                        ({"hosts": ("-x.org",)}, "'-x.org'")])
def test_bad_days_or_hosts_are_refused_by_name(tmp_path, bad, match):
    d = tmp_path / "certs"
    certs.init_ca(d)
    with pytest.raises(certs.CertError, match=match):
        certs.issue(d, ["uav_0"], **bad)
    assert not (d / "uav_0.pem").exists()


def test_issuing_needs_a_ca_and_a_private_directory(tmp_path):
    with pytest.raises(certs.CertError, match="certs init"):
        certs.issue(tmp_path / "none", ["uav_0"])
    open_dir = tmp_path / "open"
    open_dir.mkdir(mode=0o755)
    os.chmod(open_dir, 0o755)
    with pytest.raises(certs.CertError, match="chmod 700"):
        certs.init_ca(open_dir)


def test_check_tls_files_names_each_usual_reason(tmp_path, fleet):
    ok = certs.tls_files(fleet, "uav_0")
    assert ok == TlsFiles(str(fleet / "ca.pem"), str(fleet / "uav_0.pem"), str(fleet / "uav_0.key"))
    assert certs.check_tls_files(ok) == [] and certs.check_tls_files(ok, name="uav_0") == []

    def one(problems, *words):
        assert len(problems) == 1 and all(w in problems[0] for w in words), problems

    one(certs.check_tls_files(ok, name="uav_1"), "'uav_0'", "'uav_1'")
    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=400)
    problems = certs.check_tls_files(ok, now=later)
    assert len(problems) == 2 and all("expired" in p for p in problems), problems
    earlier = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=1)
    problems = certs.check_tls_files(ok, now=earlier)
    assert len(problems) == 2 and all("not valid yet" in p for p in problems), problems
    one(certs.check_tls_files(TlsFiles(ok.ca_pem, ok.cert_pem, str(tmp_path / "none.key"))), "does not exist")
    one(certs.check_tls_files(TlsFiles(ok.ca_pem, ok.cert_pem, str(fleet / "router.key"))), "not the key")
    other = tmp_path / "other"
    certs.init_ca(other)
    one(certs.check_tls_files(TlsFiles(str(other / "ca.pem"), ok.cert_pem, ok.key_pem)), "not signed by the CA")
    loose = tmp_path / "loose.key"
    loose.write_bytes((fleet / "uav_0.key").read_bytes())
    os.chmod(loose, 0o644)
    one(certs.check_tls_files(TlsFiles(ok.ca_pem, ok.cert_pem, str(loose))), "chmod 600", "644")
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate")
    one(certs.check_tls_files(TlsFiles(ok.ca_pem, str(garbage), ok.key_pem)), "not a PEM certificate")


def test_an_expired_certificate_is_detected_at_its_end(tmp_path):
    d = tmp_path / "certs"
    certs.init_ca(d, days=10)
    certs.issue(d, ["uav_0"], days=1)
    files = certs.tls_files(d, "uav_0")
    end = _cert(d / "uav_0.pem").not_valid_after_utc
    assert certs.check_tls_files(files, now=end - dt.timedelta(minutes=1)) == []
    problems = certs.check_tls_files(files, now=end + dt.timedelta(minutes=1))
    assert len(problems) == 1 and "expired" in problems[0] and files.cert_pem in problems[0]


def _key_texts(d) -> list[str]:
    """Each key file's base64 body, and a line of it: what a leak would show."""
    out = []
    for key in d.glob("*.key"):
        body = "".join(line for line in key.read_text().splitlines() if not line.startswith("-----"))
        assert base64.b64decode(body)
        out += [body, key.read_text().splitlines()[1]]
    return out


def test_the_cli_makes_a_fleet_and_prints_paths_only(tmp_path, capsys):
    d = tmp_path / "fleet"
    assert cli_main(["certs", "init", str(d), "--days", "20"]) == 0
    assert cli_main(["certs", "issue", str(d), "uav_0", "world"]) == 0
    assert cli_main(["certs", "issue", str(d), "router", "--host", "192.168.7.1"]) == 0
    assert cli_main(["certs", "issue", str(d), "uav_9", "--router"]) == 0
    assert cli_main(["certs", "check", str(d), "uav_0", "router", "uav_9"]) == 0
    out, err = capsys.readouterr()
    printed = out + err
    for name in ("ca.pem", "ca.key", "uav_0.pem", "uav_0.key", "world.pem", "world.key", "router.pem"):
        assert str(d / name) in printed
    assert "PRIVATE KEY" not in printed
    for text in _key_texts(d):
        assert text not in printed
    # check reports each certificate's profile
    assert "uav_0: ok [node profile (clientAuth)]" in out
    assert "router: ok [router profile (serverAuth, clientAuth; 127.0.0.1, 192.168.7.1, localhost)]" in out
    assert "uav_9: ok [router profile (serverAuth, clientAuth; 127.0.0.1, localhost)]" in out
    san = _cert(d / "router.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("192.168.7.1") in san.get_values_for_type(x509.IPAddress)
    # a profile asked for that a certificate does not have fails the check, saying how to fix it
    assert cli_main(["certs", "check", str(d), "uav_9", "--profile", "node"]) == 1
    assert "could serve as the router" in capsys.readouterr().out
    assert cli_main(["certs", "issue", str(d), "world", "--host", "192.168.7.1", "--overwrite"]) == 2
    assert "node profile" in capsys.readouterr().err
    assert cli_main(["certs", "issue", str(d), "uav_0"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert cli_main(["certs", "issue", str(d), "bad/name"]) == 2
    assert "'bad/name'" in capsys.readouterr().err
    os.chmod(d / "uav_0.key", 0o640)
    assert cli_main(["certs", "check", str(d), "uav_0"]) == 1
    out, err = capsys.readouterr()
    assert "chmod 600" in out + err
    for text in _key_texts(d):
        assert text not in out + err


def test_certs_acl_prints_the_rules_a_router_file_takes(capsys):
    """``swarmtrack certs acl`` for a ground router: the team's rules and limits as Zenoh JSON5 that Zenoh accepts."""
    import json

    import zenoh

    from common.access import access_control, limits
    from experiments.cli import main

    assert main(["certs", "acl", "--run", "r1", "--agents", "3"]) == 0
    data = json.loads(capsys.readouterr().out)
    team = ["uav_0", "uav_1", "uav_2"]
    assert data == {"access_control": access_control("r1", team), **limits("r1", team)}
    conf = zenoh.Config()
    for key, value in data.items():
        conf.insert_json5(key, json.dumps(value))
