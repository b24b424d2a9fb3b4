"""`hfmpc secrets init`: what it writes (users, modes, the folder kept out of git), the certificates (signed by the
deployment's CA, named by their user, valid for the hosts that clients dial), and that the routers it configures
may listen beyond loopback while the test profile may not."""
from __future__ import annotations

import base64
import json
import stat
import subprocess

import pytest
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from hfmpc.common.errors import InputError
from hfmpc.services.cli import main
from hfmpc.services.router.pki import CertificateAuthority
from hfmpc.services.router.profiles import VEHICLE_ROUTER_USER, users
from hfmpc.services.router.router import router_config
from router_rig import DEPLOY

VEHICLES = ("cf1", "cf2")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("init") / "secrets"
    assert main(["secrets", "init", "--vehicles", ",".join(VEHICLES), "--out", str(out),
                 "--ground-host", "10.0.0.1", "--ground-host", "ground.lab"]) == 0
    return out


def _json5(path) -> dict:
    return json.loads("".join(line for line in path.read_text().splitlines() if not line.startswith("//")))


def _certificate(config: dict, side: str) -> x509.Certificate:
    return x509.load_pem_x509_certificate(base64.b64decode(config["transport"]["link"]["tls"][
        f"{side}_certificate_base64"]))


def _usages(certificate: x509.Certificate) -> list:
    return list(certificate.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)


def _common_name(certificate: x509.Certificate) -> str:
    return certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def test_every_user_gets_a_random_password_and_a_client_config(folder):
    lines = (folder / "credentials.txt").read_text().splitlines()
    credentials = dict(line.split(":", 1) for line in lines)
    assert sorted(credentials) == sorted(users(VEHICLES, vehicle_router=True))
    assert len(set(credentials.values())) == len(credentials) and min(map(len, credentials.values())) >= 32
    clients = sorted(p.stem for p in (folder / "clients").glob("*.json5"))
    assert clients == sorted(u for u in credentials if u != VEHICLE_ROUTER_USER)
    planner = _json5(folder / "clients" / "planner@cf2.json5")
    assert planner["transport"]["auth"]["usrpwd"] == {"user": "planner@cf2", "password": credentials["planner@cf2"]}
    assert planner["connect"]["endpoints"] == ["tls/127.0.0.1:7447"] and planner["mode"] == "client"
    vehicle_side = dict(line.split(":", 1) for line in (folder / "credentials-vehicle.txt").read_text().splitlines())
    assert sorted(vehicle_side) == sorted(["crazyflie@cf1", "crazyflie@cf2", "mocap_sim@cf1", "mocap_sim@cf2",
                                           "mocap", "recorder"])
    assert all(credentials[u] == p for u, p in vehicle_side.items())


def test_files_are_private_and_the_folder_stays_out_of_git(folder, tmp_path):
    for path in folder.rglob("*"):
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o700 if path.is_dir() else 0o600), (path, oct(mode))
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    repo = tmp_path / "repo"
    repo.mkdir()
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    assert main(["secrets", "init", "--out", str(repo / "anywhere" / "secrets")]) == 0
    status = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=all"],
                            check=True, capture_output=True, text=True).stdout
    assert status == "", status


def test_certificates_chain_to_the_deployments_ca_and_name_their_user(folder):
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for path in (folder / "clients").glob("*.json5"):
        certificate = _certificate(_json5(path), "connect")
        certificate.verify_directly_issued_by(ca)
        assert _common_name(certificate) == path.stem
        assert _usages(certificate) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    ground = _certificate(_json5(folder / "router.json5"), "listen")
    ground.verify_directly_issued_by(ca)
    assert _usages(ground) == [ExtendedKeyUsageOID.SERVER_AUTH]      # it never dials: no client may pose as it
    names = ground.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "ground.lab"} <= set(names.get_values_for_type(x509.DNSName))
    assert {"127.0.0.1", "10.0.0.1"} <= {str(ip) for ip in names.get_values_for_type(x509.IPAddress)}
    vehicle = _json5(folder / "router-vehicle.json5")
    assert _common_name(_certificate(vehicle, "connect")) == VEHICLE_ROUTER_USER
    assert set(_usages(_certificate(vehicle, "listen"))) == {ExtendedKeyUsageOID.CLIENT_AUTH,
                                                           ExtendedKeyUsageOID.SERVER_AUTH}
    assert vehicle["connect"]["endpoints"] == ["tls/10.0.0.1:7447"]


def test_the_ca_key_is_written_nowhere(folder):
    ca_key = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes()).public_key()
    assert isinstance(ca_key, ec.EllipticCurvePublicKey)
    texts = [p.read_text() for p in folder.rglob("*") if p.is_file()]
    assert not any("PRIVATE KEY" in text for text in texts)     # no key in the clear: only the configs' inline ones
    encoded = [k.split('"')[0] for text in texts for k in text.split('private_key_base64": "')[1:]]
    keys = [base64.b64decode(k) for k in encoded]
    assert len(keys) == 13 + 1 + 2      # one per client user, the ground router's, the vehicle router's (twice)
    assert all(load_pem_private_key(k, None).public_key() != ca_key for k in keys)


def test_a_generated_router_may_listen_beyond_loopback_and_the_test_profile_may_not(folder):
    router_config(folder / "router.json5", listen=["tls/0.0.0.0:7447"])
    router_config(folder / "router-vehicle.json5")
    with pytest.raises(InputError, match="--listen='tcp/0.0.0.0:7447': reaches beyond loopback without TLS"):
        router_config(folder / "router.json5", listen=["tcp/0.0.0.0:7447"])
    with pytest.raises(InputError, match="--credentials=.*test-credentials.txt'.*public test credentials"):
        router_config(folder / "router.json5", credentials=DEPLOY / "test-credentials.txt")
    with pytest.raises(InputError, match="without TLS"):
        router_config(DEPLOY / "router.json5", listen=["tcp/0.0.0.0:7447"])


def test_an_existing_folder_needs_force_and_force_replaces_every_secret(tmp_path, capsys):
    out = tmp_path / "secrets"
    assert main(["secrets", "init", "--vehicles", "cf1,cf2", "--out", str(out), "--ground-host", "10.0.0.1"]) == 0
    before = (out / "credentials.txt").read_text()
    assert main(["secrets", "init", "--out", str(out)]) == 2
    assert "--out" in capsys.readouterr().err and (out / "credentials.txt").read_text() == before
    (out / "credentials.txt").chmod(0o644)      # a copy someone made readable: replaced without a readable moment
    assert main(["secrets", "init", "--vehicles", "cf1", "--out", str(out), "--force"]) == 0
    assert (out / "credentials.txt").read_text() != before
    assert stat.S_IMODE((out / "credentials.txt").stat().st_mode) == 0o600
    assert not (out / "clients" / "planner@cf2.json5").exists()
    assert not (out / "router-vehicle.json5").exists() and not (out / "credentials-vehicle.txt").exists()
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [".gitignore"]   # no temporaries


def test_force_replaces_only_a_folder_that_secrets_init_wrote(tmp_path, capsys):
    other = tmp_path / "deploy"
    other.mkdir()
    (other / "router.json5").write_text("{}")
    assert main(["secrets", "init", "--out", str(other), "--force"]) == 2
    assert "was not written by `hfmpc secrets init`" in capsys.readouterr().err
    assert (other / "router.json5").read_text() == "{}" and sorted(p.name for p in other.iterdir()) == ["router.json5"]


@pytest.mark.parametrize("argv, match", [
    (["--ground-host", "not a host"], "--ground-host='not a host'"),
    (["--vehicles", "cf1,field"], "--vehicles='field'"),
    (["--ground-host", "0.0.0.0"], "--ground-host='0.0.0.0': is no host's address"),
    (["--vehicles", "cf1,cf1"], "distinct"),
    (["--vehicles", "cf@1"], "must not contain"),
])
def test_bad_arguments_are_one_line_naming_the_option(argv, match, tmp_path, capsys):
    assert main(["secrets", "init", "--out", str(tmp_path / "s"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err, err
    assert not (tmp_path / "s").exists()


def test_a_certificate_of_another_ca_of_the_same_name_fails_the_signature_check():
    ours, theirs = CertificateAuthority(), CertificateAuthority()
    issued = x509.load_pem_x509_certificate(theirs.issue("planner@cf1").certificate_pem)
    with pytest.raises(InvalidSignature):
        issued.verify_directly_issued_by(ours.certificate)
    x509.load_pem_x509_certificate(ours.issue("planner@cf1").certificate_pem).verify_directly_issued_by(
        ours.certificate)


def test_without_a_ground_host_there_is_no_vehicle_router(tmp_path):
    out = tmp_path / "one-machine"
    assert main(["secrets", "init", "--out", str(out)]) == 0
    assert not (out / "router-vehicle.json5").exists() and not (out / "credentials-vehicle.txt").exists()
    assert VEHICLE_ROUTER_USER not in (out / "credentials.txt").read_text()
    assert '"vehicle-router"' not in (out / "router.json5").read_text()
