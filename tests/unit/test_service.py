"""Shared service helpers: Zenoh options to config, counters."""

import argparse
import json

from cofuse.shared import service


def parse(*argv):
    parser = argparse.ArgumentParser()
    service.add_zenoh_arguments(parser)
    return service.zenoh_settings(parser.parse_args(list(argv)))


def test_client_default_connects_to_local_router_without_scouting():
    config = parse().to_config()
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == [service.DEFAULT_ROUTER]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/timeout_ms")) == service.CONNECT_ATTEMPT_MS
    assert json.loads(config.get_json("connect/retry"))["period_init_ms"] == 100


def test_router_default_listens_locally():
    config = parse("--mode", "router").to_config()
    assert json.loads(config.get_json("listen/endpoints")) == [service.DEFAULT_ROUTER]


def test_explicit_endpoints_and_config_file(tmp_path):
    settings = parse("--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2")
    assert json.loads(settings.to_config().get_json("connect/endpoints")) == [
        "tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9"] } }')
    config = parse("--config", str(path)).to_config()
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(parse("--config", str(path), "--mode", "client").to_config()
                      .get_json("mode")) == "client"


def test_counters_count_every_drop_and_log_the_first(caplog):
    counters = service.Counters(["frames"])
    for _ in range(3):
        counters.drop("bad_fcs", "frame 1")
    counters.add("frames", 2)
    assert counters.snapshot() == {"frames": 2, "bad_fcs": 3}
    assert sum("bad_fcs" in r.message for r in caplog.records) == 1
