"""compose.yaml and the Dockerfile, checked statically (Docker is not available here): the YAML
parses, every service runs a real `cofuse` subcommand whose own parser accepts its arguments and
whose site file (through the mounted configs/) names its gateway or node, every image is pinned,
serial devices are passed through to the services that read them; and configs/secure/'s override
gives every service its role's --config and nothing else."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import json5
import pytest
import yaml
from cryptography import x509

from cofuse.services.certs import cli as certs
from cofuse.services.certs.generate import generate
from cofuse.services.cli import COMMANDS
from cofuse.services.up.plan import ROLE_OF_SERVICE
from cofuse.shared.site import load_site

REPO = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((REPO / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
COFUSE_SERVICES = {name: s for name, s in SERVICES.items() if "build" in s}
# name:tag or name@sha256:digest, with a tag other than latest
PINNED = re.compile(r"^[\w./-]+(:(?!latest$)[\w.-]+|@sha256:[0-9a-f]{64})$")


class ParserExit(Exception):
    pass


class StrictParser(argparse.ArgumentParser):
    def error(self, message: str):
        raise ParserExit(message)


def parse(command: list[str]) -> argparse.Namespace:
    module_name, _ = COMMANDS[command[0]]
    parser = StrictParser(prog=f"cofuse {command[0]}")
    importlib.import_module(module_name).add_arguments(parser)
    return parser.parse_args(command[1:])


def host_path(service: dict, container_path: str) -> Path:
    """The file on the host that a container path of `service` is mounted from."""
    for volume in service.get("volumes", []):
        source, target = volume.split(":")[:2]
        if container_path.startswith(target.rstrip("/") + "/") and source.startswith("."):
            return REPO / source / container_path[len(target.rstrip("/")) + 1:]
    raise AssertionError(f"{container_path} is not mounted from the repository")


def test_the_router_is_the_official_zenoh_image_of_the_projects_version():
    assert SERVICES["zenoh"]["image"] == "eclipse/zenoh:1.10.2"
    for port in SERVICES["zenoh"].get("ports", []):
        assert port.startswith("127.0.0.1:"), f"the router is published beyond loopback: {port}"


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_every_image_is_pinned(name):
    image = SERVICES[name]["image"]
    assert PINNED.match(image), f"{name}: image {image!r} has no tag or digest, or is latest"


def test_the_dockerfile_base_image_is_pinned_and_installs_the_project():
    dockerfile = (REPO / "Dockerfile").read_text()
    bases = re.findall(r"^FROM\s+(\S+)", dockerfile, flags=re.MULTILINE)
    assert bases and all(PINNED.match(base) for base in bases), bases
    assert all(base.startswith("python:3.11") for base in bases), bases
    assert re.search(r"^RUN pip install \.", dockerfile, flags=re.MULTILINE)
    assert 'ENTRYPOINT ["cofuse"]' in dockerfile
    for copied in re.findall(r"^COPY\s+(.+?)\s+\S+$", dockerfile, flags=re.MULTILINE):
        for source in copied.split():
            assert (REPO / source).exists(), f"the Dockerfile copies {source}, which is missing"


def test_every_service_but_the_router_is_built_from_the_projects_dockerfile():
    assert set(COFUSE_SERVICES) == set(SERVICES) - {"zenoh"}
    for name, service in COFUSE_SERVICES.items():
        assert service["build"] == ".", name
        assert "zenoh" in service.get("depends_on", []), name


@pytest.mark.parametrize("name", sorted(COFUSE_SERVICES))
def test_every_command_is_a_cofuse_subcommand_its_parser_accepts(name):
    command = COFUSE_SERVICES[name]["command"]
    assert command[0] in COMMANDS, f"{name}: `cofuse {command[0]}` does not exist"
    args = parse(command)
    assert args.connect == ["tcp/zenoh:7447"], f"{name} does not join the compose router"
    site = load_site(host_path(COFUSE_SERVICES[name], args.site_config))
    if command[0] == "ingest":
        assert args.gateway in {g.name for g in site.gateways}
    if command[0] == "attitude":
        assert args.node in site.formation_of_node


@pytest.mark.parametrize("name", sorted(n for n, s in COFUSE_SERVICES.items()
                                        if s["command"][0] in ("ingest", "attitude")))
def test_serial_readers_get_their_device_passed_through(name):
    service = COFUSE_SERVICES[name]
    port = parse(service["command"]).port
    targets = [device.rsplit(":", 1)[1] for device in service.get("devices", [])]
    assert port in targets, f"{name} reads {port}, which is not among its devices {targets}"


def test_the_parser_check_is_not_vacuous():
    with pytest.raises(ParserExit):
        parse(["fuse", "--no-such-option"])


SECURE = yaml.safe_load((REPO / "configs" / "secure" / "compose.secure.yaml").read_text())
SECURE_DIR = "/etc/cofuse-secure"


def test_the_secure_override_locks_down_every_service():
    assert set(SECURE["services"]) == set(SERVICES)
    for name, service in SECURE["services"].items():
        assert "./secrets:/etc/cofuse-secure:ro" in service["volumes"], name
    assert SECURE["services"]["zenoh"]["command"] == ["-c", f"{SECURE_DIR}/zenoh/router.json5"]


@pytest.mark.parametrize("name", sorted(COFUSE_SERVICES))
def test_the_secure_override_gives_each_service_its_roles_config_and_nothing_else(name):
    command = SECURE["services"][name]["command"]
    args = parse(command)
    assert args.connect == [] and args.listen == [], name
    assert args.config == f"{SECURE_DIR}/zenoh/{ROLE_OF_SERVICE[command[0]]}.json5"
    base = COFUSE_SERVICES[name]["command"]
    connect = base.index("--connect")
    config = command.index("--config")
    assert base[:connect] + base[connect + 2:] == command[:config] + command[config + 2:], \
        f"{name}: the secure command differs from compose.yaml's beyond --connect/--config"


def test_the_documented_certs_command_fits_the_override(tmp_path):
    parser = argparse.ArgumentParser()
    certs.add_arguments(parser)
    comment = (REPO / "configs" / "secure" / "compose.secure.yaml").read_text()
    assert "--listen 'tls/[::]:7447' --connect tls/zenoh:7447" in comment
    assert f"--installed-at {SECURE_DIR}" in comment
    files = generate(certs.build_config(parser.parse_args([
        "--out", str(tmp_path), "--listen", "tls/[::]:7447", "--connect", "tls/zenoh:7447",
        "--installed-at", SECURE_DIR])))
    fuser = json5.loads(files.role_config("fuser").read_text())
    assert fuser["connect"]["endpoints"] == ["tls/zenoh:7447"]
    assert fuser["transport"]["link"]["tls"]["root_ca_certificate"] == f"{SECURE_DIR}/ca.pem"
    router = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "zenoh" in names.get_values_for_type(x509.DNSName)


def test_the_two_router_override_puts_the_fusers_on_the_second_router():
    override = yaml.safe_load((REPO / "compose.two-routers.yaml").read_text())["services"]
    second = override["zenoh-fusers"]
    assert second["image"] == SERVICES["zenoh"]["image"]
    config = (REPO / "configs" / "zenoh" / second["command"][-1].rsplit("/", 1)[-1]).read_text()
    assert '"tcp/zenoh:7447"' in config and '"tcp/[::]:7448"' in config
    fusers = {name: s for name, s in override.items() if s.get("command", [None])[0] == "fuse"}
    assert len(fusers) == 2
    instances = set()
    for name, service in fusers.items():
        args = parse(service["command"])
        assert args.connect == ["tcp/zenoh-fusers:7448"], name
        instances.add(args.instance)
    assert len(instances) == 2  # distinct instances share the formations
    for name in ("ingest", "calibrate"):
        assert parse(SERVICES[name]["command"]).connect == ["tcp/zenoh:7447"]
