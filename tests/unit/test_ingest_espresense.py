"""`cofuse ingest-espresense` logic: ESPresense device reports → readings through the site file's
espresense ids, each kind of bad input dropped under its own reason, readings → RssBatch of
independent receivers, the MQTT URL and options, the bounded inbox."""

import argparse
import json
import logging
from pathlib import Path

import msgspec
import pytest
from cofuse.services.ingest_espresense import cli
from cofuse.services.ingest_espresense.mqtt import Inbox, MqttSettings, parse_mqtt_url
from cofuse.services.ingest_espresense.translate import (
    DROP_REASONS,
    MAX_PAYLOAD_BYTES,
    DeviceReportTranslator,
    Reading,
    batches,
    too_large,
)
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import RssBatch, decode, encode
from cofuse.shared.service import Counters
from cofuse.shared.site import Site, load_site

SITE_FILE = Path(__file__).resolve().parents[2] / "configs" / "site-espresense.toml"
TAG = "irk:00112233445566778899aabbccddeeff"  # the tag's espresense_id; the badge goes by name


def report(rssi: object = -67.5, **extra: object) -> bytes:
    """A device report as ESPresense firmware writes it (BleFingerprint::fill)."""
    fields = {"mac": "5c:f3:70:01:02:03", "id": TAG, "name": "walker", "rssi@1m": -59,
              "rssi": rssi, "rxAdj": 0, "rssiVar": 1.25, "distance": 2.51, "var": 0.32,
              "int": 312}
    fields.update(extra)
    return json.dumps(fields).encode()


@pytest.fixture
def site() -> Site:
    return load_site(SITE_FILE)


@pytest.fixture
def counters() -> Counters:
    return Counters(DROP_REASONS)


def test_ids_map_to_nodes_explicitly_or_by_name(site, counters):
    translator = DeviceReportTranslator(site, counters)
    assert translator.subscription == "espresense/devices/+/+"
    assert translator.translate(f"espresense/devices/{TAG}/living_room", report(-67.5), 7) == \
        Reading(t_ns=7, formation="walker", node="tag", rn="rn1", rss_dbm=-67.5)
    # Without espresense_id the name is the id, for reference and mobile nodes alike.
    assert translator.translate("espresense/devices/badge/kitchen", report(-80), 9) == \
        Reading(t_ns=9, formation="visitor", node="badge", rn="kitchen", rss_dbm=-80.0)
    assert not any(counters.snapshot().values())


def test_a_prefix_of_several_levels(site, counters):
    translator = DeviceReportTranslator(site, counters, prefix="home/ble")
    assert translator.subscription == "home/ble/devices/+/+"
    assert translator.translate("home/ble/devices/badge/kitchen", report(), 1) is not None
    assert translator.translate("espresense/devices/badge/kitchen", report(), 1) is None
    assert counters["bad_topic"] == 1


@pytest.mark.parametrize("topic, payload, reason", [
    ("espresense/devices//living_room", report(), "bad_topic"),
    ("espresense/devices/badge/", report(), "bad_topic"),
    ("espresense/devices/badge/kitchen/name", report(), "bad_topic"),
    ("espresense/rooms/kitchen", report(), "bad_topic"),
    ("espresense/devices/badge/kitchen", b"", "empty_payload"),
    ("espresense/devices/tv:samsung/kitchen", report(), "unknown_device"),
    ("espresense/devices/badge/garage", report(), "unknown_node"),
    ("espresense/devices/badge/kitchen", b'{"rssi": -60', "bad_json"),
    ("espresense/devices/badge/kitchen", b'{"rssi":nan}', "bad_json"),  # old firmware's NaN
    ("espresense/devices/badge/kitchen", b"\xff\xfe{}", "bad_json"),
    ("espresense/devices/badge/kitchen", b"[-60]", "bad_json"),
    ("espresense/devices/badge/kitchen", b"[" * 3000, "bad_json"),  # deeper than the parser goes
    ("espresense/devices/badge/kitchen", json.dumps({"distance": 1.0}).encode(), "missing_rssi"),
    ("espresense/devices/badge/kitchen", report("-60"), "non_numeric_rssi"),
    ("espresense/devices/badge/kitchen", report(None), "non_numeric_rssi"),
    ("espresense/devices/badge/kitchen", report(True), "non_numeric_rssi"),
    ("espresense/devices/badge/kitchen", report([-60]), "non_numeric_rssi"),
    ("espresense/devices/badge/kitchen", b'{"rssi": NaN}', "non_finite_rssi"),
    ("espresense/devices/badge/kitchen", b'{"rssi": -Infinity}', "non_finite_rssi"),
    ("espresense/devices/badge/kitchen", b'{"rssi": -1e400}', "non_finite_rssi"),
    ("espresense/devices/badge/kitchen", b'{"rssi": -1' + b"0" * 400 + b"}", "non_finite_rssi"),
    ("espresense/devices/badge/kitchen", report(0), "out_of_range_rssi"),
    ("espresense/devices/badge/kitchen", report(3.5), "out_of_range_rssi"),
    ("espresense/devices/badge/kitchen", report(-120.5), "out_of_range_rssi"),
])
def test_each_bad_input_is_dropped_under_its_reason(site, counters, caplog, topic, payload,
                                                    reason):
    translator = DeviceReportTranslator(site, counters)
    with caplog.at_level(logging.WARNING):
        assert translator.translate(topic, payload, 1) is None
        assert translator.translate(topic, payload, 2) is None
    assert {name: n for name, n in counters.snapshot().items() if n} == {reason: 2}
    assert sum(f"dropped ({reason})" in r.getMessage() for r in caplog.records) == 1


def test_range_limits_are_inclusive_below_exclusive_above(site, counters):
    translator = DeviceReportTranslator(site, counters)
    assert translator.translate("espresense/devices/badge/kitchen", report(-120), 1).rss_dbm == -120
    assert translator.translate("espresense/devices/badge/kitchen", report(-0.01), 1) is not None


def test_oversized_payloads_are_refused_on_receipt():
    assert not too_large(b"x" * MAX_PAYLOAD_BYTES)
    assert too_large(b"x" * (MAX_PAYLOAD_BYTES + 1))
    # A real report with every optional field is far below the limit.
    assert len(report(name="x" * 64, mV=3000, batt=97, temp=21.5, rh=40.0, irk="0" * 32)) < 600


def test_prefix_is_checked(site, counters):
    for bad in ("", "a//b", "/espresense", "espresense/", "esp+", "#"):
        with pytest.raises(ValueError, match="topic prefix"):
            DeviceReportTranslator(site, counters, prefix=bad)


def reading(t_ns, node, rn, rss, formation=None):
    return Reading(t_ns=t_ns, formation=formation or {"tag": "walker", "badge": "visitor"}[node],
                   node=node, rn=rn, rss_dbm=rss)


def test_a_lone_reading_is_one_batch_at_its_own_time():
    [batch] = batches([reading(5, "tag", "rn1", -60.0)], "esp")
    assert batch == RssBatch(t_ns=5, gateway="esp", formation="walker", node="tag",
                             beacon_seq=None, rn=["rn1"], rss_dbm=[-60.0])
    assert decode(RssBatch, encode(batch)).reading_times() == [5]


def test_readings_that_arrive_together_are_one_batch_per_device_with_their_times():
    out = batches([reading(5, "tag", "rn1", -60.0), reading(6, "badge", "kitchen", -70.0),
                   reading(8, "tag", "rn1", -61.0), reading(9, "tag", "rn3", -75.0)], "esp")
    assert [(b.node, b.t_ns, b.rn, b.rss_dbm, b.rss_t_ns, b.beacon_seq) for b in out] == [
        ("tag", 9, ["rn1", "rn1", "rn3"], [-60.0, -61.0, -75.0], [5, 8, 9], None),
        ("badge", 6, ["kitchen"], [-70.0], [], None)]
    assert batches([], "esp") == []


@pytest.mark.parametrize("url, expected", [
    ("mqtt://127.0.0.1:1883", MqttSettings(host="127.0.0.1", port=1883)),
    ("mqtt://broker.lan", MqttSettings(host="broker.lan", port=1883)),
    ("mqtt://user@broker:1884", MqttSettings(host="broker", port=1884, username="user")),
    ("mqtt://us%40er:p%3Ass@broker", MqttSettings(host="broker", username="us@er",
                                                  password="p:ss")),
    ("mqtt://[::1]:1883/", MqttSettings(host="::1", port=1883)),
])
def test_mqtt_urls(url, expected):
    assert parse_mqtt_url(url) == expected


@pytest.mark.parametrize("url, fragment", [
    ("mqtts://broker:8883", "not an mqtt://"),
    ("tcp://broker:1883", "not an mqtt://"),
    ("broker:1883", "not an mqtt://"),
    ("mqtt://broker:99999", "port"),
    ("mqtt://broker:http", "port"),
    ("mqtt://:1883", "no host"),
    ("mqtt://broker/espresense", "no path"),
])
def test_bad_mqtt_urls(url, fragment):
    with pytest.raises(ValueError, match=fragment):
        parse_mqtt_url(url)


def test_the_password_never_shows_in_a_repr():
    settings = parse_mqtt_url("mqtt://cofuse:hunter2@broker")
    assert "hunter2" not in repr(settings) and "hunter2" not in settings.url


def test_inbox_is_bounded_in_messages_and_in_bytes():
    inbox = Inbox(max_items=3, max_bytes=100)
    assert inbox.offer(1, "t", b"a" * 10) and inbox.offer(2, "t", b"b" * 10)
    assert not inbox.offer(3, "t", b"c" * 90)  # 22 + 91 bytes > 100
    assert inbox.offer(4, "t", b"d")
    assert not inbox.offer(5, "t", b"e")  # 3 messages
    assert [t for t, _, _ in inbox.take(timeout=0, limit=2)] == [1, 2]
    assert inbox.offer(6, "t", b"f" * 60)  # room again after taking
    assert [t for t, _, _ in inbox.take(timeout=0, limit=10)] == [4, 6]
    assert inbox.take(timeout=0.01, limit=10) == []


def parse(tmp_path, *argv):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(["--site-config", str(SITE_FILE), *argv])


def test_options_build_the_config(tmp_path):
    config = cli.build_config(parse(tmp_path))
    assert config.mqtt == MqttSettings(host="127.0.0.1", port=1883)
    assert (config.topic_prefix, config.gateway, config.site.site) == ("espresense", "espresense",
                                                                       "home")
    secret = tmp_path / "secret"
    secret.write_text("s3cret\nignored\n")
    config = cli.build_config(parse(tmp_path, "--mqtt", "mqtt://old:pw@10.0.0.5:1884",
                                    "--mqtt-user", "cofuse", "--mqtt-password-file", str(secret),
                                    "--topic-prefix", "home/ble", "--gateway", "esp-east"))
    assert config.mqtt == MqttSettings(host="10.0.0.5", port=1884, username="cofuse",
                                       password="s3cret")
    assert (config.topic_prefix, config.gateway) == ("home/ble", "esp-east")
    msgspec.json.encode(config)  # typed all the way down


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="absent: cannot read the MQTT password"):
        cli.build_config(parse(tmp_path, "--mqtt-password-file", str(tmp_path / "absent")))
    secret = tmp_path / "secret"
    secret.write_text("pw\n")
    with pytest.raises(ConfigError, match="password was given without a user"):
        cli.build_config(parse(tmp_path, "--mqtt-password-file", str(secret)))


@pytest.mark.parametrize("argv", [["--mqtt", "mqtts://b"], ["--topic-prefix", "a/#"],
                                  ["--gateway", "a/b"]])
def test_bad_options_are_usage_errors(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as info:
        parse(tmp_path, *argv)
    assert info.value.code == 2
