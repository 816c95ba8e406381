"""`cofuse ingest` options: the gateway is looked up in the site file."""

import argparse
from pathlib import Path

import pytest
from cofuse.services.ingest import cli
from cofuse.shared.config import ConfigError

SITE = Path(__file__).resolve().parents[2] / "configs" / "site.toml"


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(["--site-config", str(SITE), *argv])


def test_gateway_port_comes_from_the_site_file_unless_given():
    assert cli.build_config(args("--gateway", "gw0")).port.startswith("/dev/serial/by-id/")
    assert cli.build_config(args("--gateway", "gw0", "--port", "loop://")).port == "loop://"


def test_unknown_gateway_is_a_config_error_naming_the_known_ones():
    with pytest.raises(ConfigError, match=r"\$\.gateways`: gateway 'gw9' .*known: gw0.*--gateway"):
        cli.build_config(args("--gateway", "gw9"))


def test_a_node_without_a_radio_address_is_a_config_error_naming_the_key(tmp_path):
    path = tmp_path / "site.toml"
    path.write_text(SITE.read_text().replace("address = 0x0105\n", "", 1))
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(ConfigError, match=rf"^{path}: `\$\.reference_nodes\[4\]\.address` is "
                                          r"missing: cofuse ingest needs the radio address of "
                                          r"'rn05'"):
        cli.build_config(parser.parse_args(["--site-config", str(path), "--gateway", "gw0"]))
