"""ESPresense bridge: the BLE readings of an existing ESPresense installation, from its MQTT broker,
as cofuse RSS readings, so its devices get cofuse's fused, filtered positions without new hardware.

ESPresense's ESP32 nodes publish every BLE device they hear on `espresense/devices/{device_id}/
{node_id}` as JSON with the device's `rssi`. This bridge subscribes to that (`--topic-prefix`
changes the first level), maps each node id to a reference node and each device id to a mobile
node through the site file (`espresense_id` of a node, else its name), and publishes

  RssBatch  on cofuse/{site}/rss/{formation}/{gateway}

with `beacon_seq` absent: ESPresense nodes report on their own clocks and rates, with no beacon
round, so each reading is published as it comes (readings that arrive together go out as one
batch per device with their times in `rss_t_ns`). ESPresense reports carry no timestamp: a
reading's time is when the bridge received it. `cofuse fuse` then fuses them like any other RSS.

Unusable messages (a topic of another shape, an oversized or empty payload, an unknown device or
node, bad JSON, a missing, non-numeric, non-finite or out-of-range `rssi`) are dropped, counted by
reason in the Health counters on cofuse/{site}/health/ingest-espresense/{gateway}, and logged
once per reason. The bridge may start before the broker; it reconnects by itself after losing it
(1 s, then every 2 s), counted in `mqtt_connects` / `mqtt_disconnects`. It only reads from MQTT.

For tracking a moving device, let the ESPresense nodes report more often than their default of
once per 5 s, e.g. `mosquitto_pub -t 'espresense/rooms/*/skip_ms/set' -m 1000`; their `rssi` is
a median over the last 15 s, so fast motion is smoothed. See README, "Using an existing
ESPresense installation".

examples:
  cofuse ingest-espresense --site-config configs/site-espresense.toml
  cofuse ingest-espresense --mqtt mqtt://homeassistant.local:1883 --mqtt-user cofuse \\
      --mqtt-password-file /run/secrets/mqtt --site-config home.toml --connect tcp/10.0.0.2:7447
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import msgspec
from cofuse.services.ingest_espresense.mqtt import (
    DEFAULT_URL,
    Inbox,
    MqttSettings,
    MqttSubscription,
    parse_mqtt_url,
)
from cofuse.services.ingest_espresense.translate import (
    DEFAULT_PREFIX,
    DROP_REASONS,
    DeviceReportTranslator,
    batches,
    check_prefix,
)
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import encode
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    instance_name,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import Site, load_site

SERVICE = "ingest-espresense"
DEFAULT_GATEWAY = "espresense"
INBOX_MESSAGES = 10_000  # ESPresense nodes send a few reports per device per second at most
INBOX_BYTES = 8 * 1024 * 1024
DRAIN_MAX = 500  # messages turned into batches per loop turn
POLL_S = 0.05  # how long the loop waits for a message: bounds the Health and shutdown latency
COUNTERS = ("mqtt_connects", "mqtt_disconnects", "mqtt_refused", "mqtt_messages", "readings",
            "published_rss", "inbox_full") + DROP_REASONS


class EspresenseConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    mqtt: MqttSettings
    topic_prefix: str = DEFAULT_PREFIX
    gateway: str = DEFAULT_GATEWAY
    health_period: float = 2.0


def _mqtt_url(value: str) -> MqttSettings:
    try:
        return parse_mqtt_url(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _topic_prefix(value: str) -> str:
    try:
        return check_prefix(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("MQTT (the ESPresense side)")
    group.add_argument("--mqtt", metavar="URL", type=_mqtt_url, default=parse_mqtt_url(DEFAULT_URL),
                       help="the broker ESPresense publishes to, mqtt://[USER[:PASSWORD]@]HOST"
                            f"[:PORT] (default: {DEFAULT_URL}); a password in the URL shows in "
                            "the process list, prefer --mqtt-password-file")
    group.add_argument("--mqtt-user", metavar="NAME", default=None,
                       help="MQTT user name (overrides the URL's)")
    group.add_argument("--mqtt-password-file", metavar="FILE", type=Path, default=None,
                       help="file whose first line is the MQTT password (overrides the URL's)")
    group.add_argument("--topic-prefix", metavar="PREFIX", type=_topic_prefix,
                       default=DEFAULT_PREFIX,
                       help="first topic level(s) of the ESPresense reports: the bridge "
                            "subscribes to PREFIX/devices/+/+ (default: %(default)s)")
    parser.add_argument("--gateway", metavar="NAME", type=instance_name, default=DEFAULT_GATEWAY,
                        help="this bridge's name: the last chunk of the published rss keys and "
                             "its instance in the liveliness token and health key; give each "
                             "bridge of a site its own (default: %(default)s)")
    add_service_arguments(parser)


def build_config(args: argparse.Namespace) -> EspresenseConfig:
    site = load_site(args.site_config)
    if not site.formations:
        raise ConfigError(f"{args.site_config}: `$.mobile_nodes` is empty: no ESPresense device "
                          "is mapped to a node, so nothing would be published")
    mqtt = args.mqtt
    if args.mqtt_user is not None:
        mqtt = msgspec.structs.replace(mqtt, username=args.mqtt_user)
    if args.mqtt_password_file is not None:
        try:
            lines = args.mqtt_password_file.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{args.mqtt_password_file}: cannot read the MQTT password: "
                              f"{getattr(exc, 'strerror', None) or exc}") from None
        mqtt = msgspec.structs.replace(mqtt, password=lines[0] if lines else "")
    if mqtt.password is not None and mqtt.username is None:
        raise ConfigError("an MQTT password was given without a user (--mqtt-user or "
                          "mqtt://USER:PASSWORD@HOST)")
    return EspresenseConfig(zenoh=zenoh_settings(args), site=site, mqtt=mqtt,
                            topic_prefix=args.topic_prefix, gateway=args.gateway,
                            health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def main(config: EspresenseConfig) -> int:
    site = config.site
    counters = Counters(COUNTERS)
    translator = DeviceReportTranslator(site, counters, config.topic_prefix)
    inbox = Inbox(INBOX_MESSAGES, INBOX_BYTES)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.gateway, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        publishers = {f.name: runtime.session.declare_publisher(
            keys.rss(site.site, f.name, config.gateway)) for f in site.formations}
        # One client id per bridge and process: a broker disconnects a client whose id connects
        # again, so two bridges (or a restarted one whose old connection lingers) must differ.
        client_id = f"cofuse-{site.site}-{config.gateway}-{os.getpid()}"
        with MqttSubscription(config.mqtt, translator.subscription, inbox, counters,
                              client_id) as subscription:
            while not runtime.stopping:
                subscription.keep_subscribed()
                readings = [reading for t_ns, topic, payload in inbox.take(POLL_S, DRAIN_MAX)
                            if (reading := translator.translate(topic, payload, t_ns))
                            is not None]
                counters.add("readings", len(readings))
                for batch in batches(readings, config.gateway):
                    publishers[batch.formation].put(encode(batch))
                    counters.add("published_rss")
                runtime.tick()
    return 0
