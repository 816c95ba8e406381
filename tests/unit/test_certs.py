"""`cofuse certs`: the files of a locked-down deployment, checked without a router: the chain
verifies for every name the clients dial, the leaf is a leaf, the logins parse and agree across
files, secrets are private, and the access-control list gives each role only its rights."""

from __future__ import annotations

import argparse
import ipaddress
import json
import stat
import tomllib
from pathlib import Path

import json5
import pytest
import zenoh
from cryptography import x509
from cryptography.x509 import verification
from cryptography.x509.oid import ExtendedKeyUsageOID

from cofuse.services.certs import cli
from cofuse.services.certs.generate import CertsConfig, generate
from cofuse.services.certs.roles import ROLE_BY_NAME, ROLES, access_control
from cofuse.shared.config import ConfigError

ROLE_NAMES = {role.name for role in ROLES}


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.fixture
def out(tmp_path) -> Path:
    directory = tmp_path / "secure"
    assert cli.run(args("--out", str(directory), "--host", "gateway-pc.local",
                        "--host", "192.168.1.20")) == 0
    return directory


def certificate(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def verifier(out: Path, name: x509.verification.Subject) -> verification.ServerVerifier:
    store = verification.Store([certificate(out / "ca.pem")])
    return verification.PolicyBuilder().store(store).build_server_verifier(name)


def test_every_file_is_written_and_secrets_are_private(out):
    private = ["router-key.pem", "credentials.toml", "zenoh/users.txt", "zenoh/router.json5",
               *(f"zenoh/{name}.json5" for name in ROLE_NAMES)]
    for name in private:
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o600, name
    for name in ("ca.pem", "router.pem"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o644, name
    assert {p.name for p in (out / "zenoh").iterdir()} == {
        "router.json5", "users.txt", *(f"{name}.json5" for name in ROLE_NAMES)}


@pytest.mark.parametrize("name", [
    verification.DNSName("localhost"), verification.IPAddress(ipaddress.ip_address("127.0.0.1")),
    verification.DNSName("gateway-pc.local"),
    verification.IPAddress(ipaddress.ip_address("192.168.1.20"))])
def test_the_router_chain_verifies_for_every_name_it_is_dialled_by(out, name):
    chain = verifier(out, name).verify(certificate(out / "router.pem"), [])
    assert chain[-1] == certificate(out / "ca.pem")


def test_a_name_that_is_not_in_the_certificate_fails(out):
    with pytest.raises(verification.VerificationError):
        verifier(out, verification.DNSName("elsewhere.example")).verify(
            certificate(out / "router.pem"), [])


def test_the_router_certificate_is_a_server_leaf_and_the_ca_a_ca(out):
    leaf, ca = certificate(out / "router.pem"), certificate(out / "ca.pem")
    constraints = leaf.extensions.get_extension_for_class(x509.BasicConstraints)
    assert constraints.critical and constraints.value.ca is False
    usage = leaf.extensions.get_extension_for_class(x509.KeyUsage).value
    assert usage.digital_signature and not usage.key_cert_sign
    assert leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value == \
        x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH])
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign
    assert leaf.issuer == ca.subject
    assert not (out / "ca-key.pem").exists()


def test_the_credentials_parse_and_agree_with_the_dictionary_and_every_role_config(out):
    credentials = tomllib.loads((out / "credentials.toml").read_text())["roles"]
    assert set(credentials) == ROLE_NAMES
    passwords = [login["password"] for login in credentials.values()]
    assert len(set(passwords)) == len(passwords) and min(map(len, passwords)) >= 32
    dictionary = dict(line.split(":") for line in (out / "zenoh/users.txt").read_text().split())
    assert dictionary == {login["user"]: login["password"] for login in credentials.values()}
    for name, login in credentials.items():
        client = json5.loads((out / f"zenoh/{name}.json5").read_text())
        assert client["mode"] == "client"
        assert client["transport"]["auth"]["usrpwd"] == login
        assert client["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
        assert client["transport"]["link"]["tls"]["root_ca_certificate"] == str(
            (out / "ca.pem").resolve())
        zenoh.Config.from_json5(json.dumps(client))  # Zenoh accepts it as it is


def test_the_router_listens_on_tls_only_with_logins_and_a_default_deny_acl(out):
    router = json5.loads((out / "zenoh/router.json5").read_text())
    zenoh.Config.from_json5(json.dumps(router))
    assert router["mode"] == "router"
    assert router["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert router["transport"]["link"]["protocols"] == ["tls"]
    assert router["scouting"]["multicast"]["enabled"] is False
    assert router["transport"]["auth"]["usrpwd"] == {
        "dictionary_file": str((out / "zenoh/users.txt").resolve())}
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {n: [n] for n in ROLE_NAMES}


def allowed(acl: dict, role: str, flow: str, message: str) -> set[str]:
    """The key expressions on which `role` may send (`ingress`) or get (`egress`) `message`."""
    policy = next(p for p in acl["policies"] if p["subjects"] == [role])
    return {key for rule in acl["rules"] if rule["id"] in policy["rules"]
            and flow in rule["flows"] and message in rule["messages"]
            for key in rule["key_exprs"]}


@pytest.mark.parametrize("role, puts, reads", [
    ("gateway", {"rss/**", "calibration/samples/**", "health/ingest/*"}, set()),
    ("attitude", {"attitude/**", "health/attitude/*"}, set()),
    ("calibrate", {"calibration/model", "health/calibrate/*"},
     {"calibration/samples/**", "rss/**"}),
    ("fuser", {"estimate/**", "health/fuse/*"}, {"rss/**", "attitude/**", "calibration/model"}),
    ("consumer", set(), {"estimate/**", "health/**"}),
])
def test_each_role_may_publish_and_read_only_its_keys(role, puts, reads):
    acl = access_control(ROLES, {r.name: r.name for r in ROLES}, site="demo")

    def under(keys: set[str]) -> set[str]:
        return {f"cofuse/demo/{k}" for k in keys}

    assert allowed(acl, role, "ingress", "put") == under(puts)
    assert allowed(acl, role, "ingress", "declare_subscriber") == under(reads)
    assert allowed(acl, role, "egress", "put") == under(reads)
    assert "delete" not in {m for rule in acl["rules"] for m in rule["messages"]}


def test_only_calibrate_answers_model_queries_and_each_service_its_own_token():
    acl = access_control(ROLES, {r.name: r.name for r in ROLES})
    model = "cofuse/*/calibration/model"
    assert [r for r in ROLE_NAMES if model in allowed(acl, r, "ingress", "declare_queryable")] \
        == ["calibrate"]
    assert {r for r in ROLE_NAMES if model in allowed(acl, r, "ingress", "query")} == \
        {"fuser", "viz", "record"}
    assert allowed(acl, "sim", "ingress", "liveliness_token") == {
        "cofuse/*/alive/sim-coordinator/*", "cofuse/*/alive/sim-imu/*"}
    assert allowed(acl, "consumer", "ingress", "liveliness_token") == set()
    assert ROLE_BY_NAME["monitor"].watch_liveliness == ("alive/**",)


def test_an_earlier_run_is_kept_unless_forced(out):
    before = (out / "credentials.toml").read_text()
    with pytest.raises(ConfigError, match="exists"):
        generate(CertsConfig(out=out))
    assert (out / "credentials.toml").read_text() == before
    generate(CertsConfig(out=out, force=True))
    assert (out / "credentials.toml").read_text() != before


def test_installed_at_names_the_files_where_the_services_see_them(tmp_path):
    generate(CertsConfig(out=tmp_path, installed_at=Path("/etc/cofuse/secure")))
    fuser = json5.loads((tmp_path / "zenoh/fuser.json5").read_text())
    assert fuser["transport"]["link"]["tls"]["root_ca_certificate"] == "/etc/cofuse/secure/ca.pem"


@pytest.mark.parametrize("argv, message", [
    (("--connect", "tcp/127.0.0.1:7447"), "--connect 'tcp/127.0.0.1:7447': give a TLS endpoint"),
    (("--listen", "tls/127.0.0.1"), "--listen 'tls/127.0.0.1': give a TLS endpoint"),
    (("--days", "0"), "--days must be at least 1"),
    (("--site", "a/b"), "--site 'a/b' cannot be part of a key expression"),
])
def test_bad_options_are_configuration_errors(tmp_path, argv, message):
    with pytest.raises(ConfigError, match=message):
        cli.build_config(args("--out", str(tmp_path), *argv))


def test_the_host_of_connect_goes_into_the_certificate(tmp_path):
    config = cli.build_config(args("--out", str(tmp_path), "--connect", "tls/[fd00::5]:7447"))
    files = generate(config)
    names = certificate(files.out / "router.pem").extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("fd00::5") in names.get_values_for_type(x509.IPAddress)
