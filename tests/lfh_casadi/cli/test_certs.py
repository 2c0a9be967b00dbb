"""``lfh certs``: the rig's CA and per-host certificates, checked by openssl where it exists."""

from __future__ import annotations

import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from lfh_casadi.cli.main import main

x509 = pytest.importorskip("cryptography.x509")

RIG = """\
router = "drone"
[hosts.operator]
endpoint = "tcp/10.0.0.1:7448"
nodes = ["touch", "record"]
[hosts.drone]
endpoint = "tcp/10.0.0.2:7447"
nodes = ["tello", "mocap-state", "sdf", "record"]
[hosts.ground]
endpoint = "tcp/ground.lab:7449"
nodes = ["natnet"]
[security]
ca = "certs/ca.pem"
certs = "certs"
"""
HOSTS = {"operator": "10.0.0.1", "drone": "10.0.0.2", "ground": "ground.lab"}
OPENSSL = shutil.which("openssl")
needs_openssl = pytest.mark.skipif(OPENSSL is None, reason="no openssl binary to check with")


@pytest.fixture
def rig_file(tmp_path) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(RIG, encoding="utf-8")
    return path


def certs(rig_file: Path, out: Path, *extra: str) -> int:
    return main(["certs", str(rig_file), "--out", str(out), *extra])


def openssl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([OPENSSL, *args], capture_output=True, text=True, timeout=30)


def test_certs_names_each_host_by_common_name_and_its_endpoints_address(rig_file, tmp_path,
                                                                        capsys) -> None:
    import ipaddress

    from cryptography.x509.oid import NameOID

    out = tmp_path / "certs"
    assert certs(rig_file, out) == 0
    assert 'ca = "certs/ca.pem", certs = "certs"' in capsys.readouterr().out
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for host, address in HOSTS.items():
        cert = x509.load_pem_x509_certificate((out / f"{host}.pem").read_bytes())
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == host and cert.issuer == ca.subject
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        try:
            assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address(address)]
        except ValueError:
            assert san.get_values_for_type(x509.DNSName) == [address]
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca


def test_key_files_are_private_and_match_their_certificates(rig_file, tmp_path) -> None:
    from cryptography.hazmat.primitives import serialization

    out = tmp_path / "certs"
    out.mkdir()
    (out / "drone.key").write_text("old")
    (out / "drone.key").chmod(0o644)
    assert certs(rig_file, out, "--force") == 0
    for name in ("ca", *HOSTS):
        mode = stat.S_IMODE((out / f"{name}.key").stat().st_mode)
        assert mode == 0o600, (name, oct(mode))
        key = serialization.load_pem_private_key((out / f"{name}.key").read_bytes(), None)
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        pub = serialization.PublicFormat.SubjectPublicKeyInfo
        assert (key.public_key().public_bytes(serialization.Encoding.DER, pub)
                == cert.public_key().public_bytes(serialization.Encoding.DER, pub))


def test_existing_files_are_kept_without_force(rig_file, tmp_path, capsys) -> None:
    out = tmp_path / "certs"
    assert certs(rig_file, out) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert certs(rig_file, out) == 2
    err = capsys.readouterr().err
    assert "--force" in err and "ca.pem" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert certs(rig_file, out, "--force") == 0
    assert (out / "ca.pem").read_bytes() != before["ca.pem"]


@pytest.mark.parametrize("text, field", [
    ('robot = "r1"\n', "hosts"),
    ('[hosts.drone]\nnodes = ["tello"]\n', "hosts.drone.endpoint"),
    ('[hosts.drone]\nendpoint = "10 0 0 2"\n', "hosts.drone.endpoint"),
    ('[hosts."bad host"]\nendpoint = "tcp/10.0.0.2:7447"\n', "host"),
])
def test_a_rig_without_usable_hosts_is_refused_naming_the_field(tmp_path, capsys, text,
                                                                 field) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(text, encoding="utf-8")
    assert certs(rig, tmp_path / "out") == 2
    assert f" {field}: " in capsys.readouterr().err
    assert not (tmp_path / "out" / "ca.pem").exists()


@needs_openssl
def test_openssl_verifies_every_host_for_client_and_server_use(rig_file, tmp_path) -> None:
    out = tmp_path / "certs"
    assert certs(rig_file, out) == 0
    for host in HOSTS:
        for purpose in ("sslclient", "sslserver"):
            r = openssl("verify", "-purpose", purpose, "-CAfile", str(out / "ca.pem"),
                        str(out / f"{host}.pem"))
            assert r.returncode == 0 and ": OK" in r.stdout, (host, purpose, r.stdout, r.stderr)
    text = openssl("x509", "-in", str(out / "drone.pem"), "-noout", "-text").stdout
    assert "CN=drone" in text.replace(" = ", "=") and "IP Address:10.0.0.2" in text


@needs_openssl
def test_openssl_rejects_a_host_certificate_from_another_rigs_ca(rig_file, tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert certs(rig_file, a) == 0 and certs(rig_file, b) == 0
    r = openssl("verify", "-CAfile", str(a / "ca.pem"), str(b / "drone.pem"))
    assert r.returncode != 0
