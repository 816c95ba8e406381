"""Serial ingest: one Z-Stack coordinator's MT frames in, RSS batches and calibration samples out.

Reads the coordinator's serial line (any pyserial URL: a device path such as
/dev/serial/by-id/..., socket://HOST:PORT, loop://), frames it (SOF/LEN/FCS, resynchronising
after any bad frame), decodes AF_INCOMING_MSG with ClusterId 0xFC01 (an MN's beacon as heard by
the RNs) and 0xFC02 (RN-to-RN readings), maps ZigBee short addresses through the site file, and
publishes

  RssBatch            on cofuse/{site}/rss/{formation}/{gateway}   (one per beacon per MN)
  CalibrationSamples  on cofuse/{site}/calibration/samples/{gateway}

Anything unusable (bad FCS, truncated or oversized frames, unknown clusters or addresses, RSS
outside [-120, 0) dBm) is dropped, counted in the Health counters on
cofuse/{site}/health/ingest/{gateway}, and logged once per kind. A port that disappears is
reopened with backoff (0.1 s doubling to 1 s) without restarting.

example:
  cofuse ingest --gateway gw0 --port /dev/serial/by-id/usb-TI_CC2652R1-if00 --site-config configs/site.toml
"""

from __future__ import annotations

import argparse
import time

import msgspec
from cofuse.services.ingest.translate import FrameTranslator
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import RssBatch, encode
from cofuse.shared.mt import MtFramer
from cofuse.shared.serial_io import ReconnectingSerial
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    now_ns,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import Site, load_site, require_addresses

SERVICE = "ingest"
DEFAULT_BAUDRATE = 115200
# A coordinator sends a frame's bytes back to back; a frame still incomplete after the line has
# been quiet this long was cut short (the stack reset, the cable was pulled).
FRAME_TIMEOUT = 0.25


class IngestConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    gateway: str
    port: str
    baudrate: int = DEFAULT_BAUDRATE
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gateway", required=True, metavar="NAME",
                        help="this coordinator's name in the site file's [[gateways]]; also the "
                             "instance name and the last chunk of the published keys")
    parser.add_argument("--port", metavar="URL", default=None,
                        help="pyserial URL of the coordinator (device path, socket://HOST:PORT, "
                             "loop://); default: the gateway's `port` in the site file")
    parser.add_argument("--baudrate", type=int, default=DEFAULT_BAUDRATE,
                        help="serial speed, 8N1 (default: %(default)s, Z-Stack's default)")
    add_service_arguments(parser)


def build_config(args: argparse.Namespace) -> IngestConfig:
    site = load_site(args.site_config)
    # A frame names its sender and the nodes it heard by address: every node needs one.
    require_addresses(site, args.site_config, site.node_names, "cofuse ingest")
    try:
        gateway = site.gateway(args.gateway)
    except KeyError as exc:
        raise ConfigError(f"{args.site_config}: `$.gateways`: {exc.args[0]} (--gateway)") from None
    port = args.port or gateway.port
    if not port:
        raise ConfigError(f"{args.site_config}: the port of gateway {gateway.name!r} in "
                          "`$.gateways` is not set and no --port was given")
    return IngestConfig(zenoh=zenoh_settings(args), site=site, gateway=gateway.name, port=port,
                        baudrate=args.baudrate, health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def main(config: IngestConfig) -> int:
    site = config.site
    counters = Counters(["frames", "published_rss", "published_calibration"])
    framer = MtFramer()
    translator = FrameTranslator(site, config.gateway, counters)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.gateway, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        session = runtime.session
        rss_publishers = {f.name: session.declare_publisher(keys.rss(site.site, f.name,
                                                                     config.gateway))
                          for f in site.formations}
        calibration_publisher = session.declare_publisher(
            keys.calibration_samples(site.site, config.gateway))
        port = ReconnectingSerial(config.port, baudrate=config.baudrate, counters=counters,
                                  stop=runtime.shutdown.event)
        try:
            last_data = time.monotonic()
            while not runtime.stopping:
                data = port.read()
                t_ns = now_ns()
                if data:
                    last_data = time.monotonic()
                    frames = framer.feed(data)
                elif framer.pending and time.monotonic() - last_data > FRAME_TIMEOUT:
                    frames = framer.flush()  # the line went quiet in the middle of a frame
                else:
                    frames = []
                for frame in frames:
                    message = translator.translate(frame, t_ns)
                    if message is None:
                        continue
                    if isinstance(message, RssBatch):
                        rss_publishers[message.formation].put(encode(message))
                        counters.add("published_rss")
                    else:
                        calibration_publisher.put(encode(message))
                        counters.add("published_calibration")
                counters.merge(framer.counters, counts=("frames",))
                runtime.tick()
        finally:
            port.close()
    return 0
