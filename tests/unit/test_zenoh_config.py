"""A process's Zenoh configuration: cofuse's safe defaults, a user's --config file merged over
them (never in place of them), the options over the file, and every widening logged once."""

from __future__ import annotations

import argparse
import json
import logging

import pytest
import zenoh

from cofuse.shared import zenoh_config
from cofuse.shared.config import ConfigError
from cofuse.shared.zenoh_config import (
    CONNECT_ATTEMPT_MS,
    DEFAULT_ROUTER,
    LOOPBACK_PEER,
    ZenohSettings,
    is_loopback,
    widenings,
)


def parse(*argv: str, default_mode: str | None = None) -> ZenohSettings:
    parser = argparse.ArgumentParser()
    zenoh_config.add_zenoh_arguments(parser, default_mode=default_mode)
    return zenoh_config.zenoh_settings(parser.parse_args(list(argv)))


def value(config, key: str):
    return json.loads(config.get_json(key))


@pytest.fixture
def write(tmp_path):
    def create(text: str, name: str = "zenoh.json5") -> str:
        path = tmp_path / name
        path.write_text(text)
        return str(path)
    return create


@pytest.fixture(autouse=True)
def fresh_warnings(monkeypatch):
    monkeypatch.setattr(zenoh_config, "_warned", set())


def test_client_default_connects_to_local_router_without_scouting():
    config = parse().to_config()
    assert value(config, "mode") == "client"
    assert value(config, "connect/endpoints") == [DEFAULT_ROUTER]
    assert value(config, "listen/endpoints") == []
    assert value(config, "scouting/multicast/enabled") is False
    assert value(config, "connect/timeout_ms") == CONNECT_ATTEMPT_MS
    assert value(config, "connect/retry")["period_init_ms"] == 100
    assert widenings(config) == []


def test_router_default_listens_locally():
    config = parse(default_mode="router").to_config()
    assert value(config, "listen/endpoints") == [DEFAULT_ROUTER]
    assert value(config, "scouting/multicast/enabled") is False


@pytest.mark.parametrize("default_mode", [None, "router"])
def test_an_empty_config_file_changes_nothing(write, default_mode, caplog):
    """Issue 9 (6): an empty file made `cofuse router` listen on every interface with multicast
    scouting, and a service a peer listening on every interface."""
    keys = ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled",
            "connect/timeout_ms", "connect/retry")
    plain = parse(default_mode=default_mode).to_config()
    for text in ("", "{}", "// nothing but a comment\n{}\n"):
        merged = parse("--config", write(text or "{}"), default_mode=default_mode).to_config()
        assert {k: value(merged, k) for k in keys} == {k: value(plain, k) for k in keys}
        assert widenings(merged) == []
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_a_tls_file_keeps_the_defaults_and_adds_its_own_keys(write):
    path = write('{ transport: { auth: { usrpwd: { user: "fuser", password: "secret" } } } }')
    config = parse("--config", path).to_config()
    assert value(config, "mode") == "client"
    assert value(config, "connect/endpoints") == [DEFAULT_ROUTER]
    assert value(config, "scouting/multicast/enabled") is False
    assert value(config, "transport/auth/usrpwd/user") == "fuser"


def test_the_file_overrides_the_defaults_and_the_options_override_the_file(write):
    path = write('{ connect: { endpoints: ["tls/127.0.0.1:9000"], timeout_ms: 2000 } }')
    config = parse("--config", path).to_config()
    assert value(config, "connect/endpoints") == ["tls/127.0.0.1:9000"]
    assert value(config, "connect/timeout_ms") == 2000
    assert value(config, "connect/retry")["period_max_ms"] == 500  # the rest of the table stays
    config = parse("--config", path, "--connect", "tcp/127.0.0.1:1",
                   "--connect", "tcp/127.0.0.1:2").to_config()
    assert value(config, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    peer = write('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9"] } }', "peer.json5")
    assert value(parse("--config", peer).to_config(), "listen/endpoints") == ["tcp/127.0.0.1:9"]
    assert value(parse("--config", peer, "--mode", "client").to_config(), "mode") == "client"


def test_a_peer_listens_on_loopback_unless_told_and_is_logged_once(write, caplog):
    path = write('{ mode: "peer" }')
    settings = parse("--config", path)
    for _ in range(3):
        config = settings.to_config()
    assert value(config, "listen/endpoints") == [LOOPBACK_PEER]
    assert value(config, "scouting/multicast/enabled") is False
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "peer mode" in warnings[0] and path in warnings[0], warnings


@pytest.mark.parametrize("argv, text, widening", [
    (("--listen", "tcp/0.0.0.0:7447"), "{}", "listens on tcp/0.0.0.0:7447"),
    ((), '{ listen: { endpoints: ["tcp/[::]:7447"] } }', "listens on tcp/[::]:7447"),
    ((), "{ scouting: { multicast: { enabled: true } } }", "multicast scouting on"),
])
def test_every_widening_is_explicit_and_logged(write, caplog, argv, text, widening):
    config = parse("--config", write(text), *argv, default_mode="router").to_config()
    assert any(widening in w for w in widenings(config)), widenings(config)
    assert sum(widening in r.getMessage() for r in caplog.records
               if r.levelno == logging.WARNING) == 1


@pytest.mark.parametrize("endpoint, local", [
    ("tcp/127.0.0.1:7447", True), ("tls/[::1]:7447", True), ("tcp/localhost:7447", True),
    ("tcp/127.0.0.1:7447#iface=lo", True), ("unixsock-stream//tmp/zenoh.sock", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/[::]:7447", False), ("tls/router.example:7447", False),
    ("tcp/192.168.1.2:7447", False), ("udp/10.0.0.1:7447?rel=0", False),
])
def test_loopback_endpoints(endpoint, local):
    assert is_loopback(endpoint) is local


@pytest.mark.parametrize("text, message", [
    (None, "No such file"),
    ("{ mode: ", "not a JSON5 file"),
    ('["client"]', "a JSON5 object"),
    ('{ mode: "server" }', "`mode` must be one of client, peer, router"),
    ("{ nonsense: 1 }", "unknown field `nonsense`"),
    ('{ connect: { endpoints: ["bogus"] } }', "Endpoints must be of the form"),
])
def test_a_bad_file_is_a_configuration_error_naming_it(tmp_path, write, text, message):
    path = str(tmp_path / "missing.json5") if text is None else write(text)
    with pytest.raises(ConfigError, match=message) as error:
        parse("--config", path)
    assert path in str(error.value)


def test_the_data_queue_outlasts_a_sender_that_is_not_scheduled_for_a_while(write):
    """cofuse's processes queue 16 batches of data per link (Zenoh's maximum) of 16 KiB before
    Zenoh drops a put, not Zenoh's 2 of 64 KiB: on a loaded machine a few ms without the transmit
    thread lost readings (shared/zenoh_config.TX_QUEUE_BATCHES). The other priorities keep Zenoh's default, and a
    user's file still decides."""
    zenoh_default = zenoh.Config()
    config = parse().to_config()
    sizes = value(config, "transport/link/tx/queue/size")
    assert sizes["data"] == zenoh_config.TX_QUEUE_BATCHES == 16
    assert {k: v for k, v in sizes.items() if k != "data"} == {
        k: v for k, v in value(zenoh_default, "transport/link/tx/queue/size").items()
        if k != "data"}
    assert value(config, "transport/link/tx/batch_size") == zenoh_config.TX_BATCH_BYTES == 16384
    assert value(config, "transport/link/rx/max_message_size") == zenoh_config.MAX_MESSAGE_BYTES
    path = write("{ transport: { link: { tx: { queue: { size: { data: 4 } } } } } }")
    assert value(parse("--config", path).to_config(), "transport/link/tx/queue/size/data") == 4
    with zenoh.open(parse("--mode", "peer").to_config()) as session:  # Zenoh takes it
        assert str(session.zid())
