"""Attitude publisher: one mobile node's IMU on a serial line in, its attitude out.

Formats (see shared/imu_formats.py):
  wt901    WitMotion WT901 and relatives: 11-byte 0x55 packets; the sensor's own angle output
           (packet 0x53) is published, acceleration/rate packets are checked and skipped.
  raw-imu  text lines `t_ms,ax,ay,az,gx,gy,gz[,mx,my,mz]` (g, °/s, any magnetometer unit) fused
           into attitude with imufusion's AHRS; nothing is published during its ~3 s start-up.

Publishes AttitudeSample (roll, pitch, yaw in radians, site frame) on
cofuse/{site}/attitude/{formation}/{node} at the IMU's rate. --yaw-offset turns the sensor's
heading reference (magnetic north, or the power-up heading of a 6-axis WT901) into the site
frame: it is the site-frame yaw at which the sensor reads 0. A port that disappears is reopened
with backoff without restarting.

example:
  cofuse attitude --node mn1a --port /dev/serial/by-id/usb-1a86_USB_Serial-if00 --format wt901
"""

from __future__ import annotations

import argparse
import math
from typing import Literal

import msgspec
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.imu_formats import (
    WT901_ANGLE,
    Attitude,
    ImuFormatError,
    LineFramer,
    RawImuFusion,
    Wt901Framer,
    parse_raw_imu_line,
    wt901_attitude,
)
from cofuse.shared.messages import AttitudeSample, MessageError, encode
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
from cofuse.shared.site import Site, load_site

SERVICE = "attitude"
ImuFormat = Literal["wt901", "raw-imu"]
DEFAULT_BAUDRATE = {"wt901": 9600, "raw-imu": 115200}


class AttitudeConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: str
    formation: str
    node: str
    port: str
    format: ImuFormat
    baudrate: int
    yaw_offset: float  # rad
    raw_rate: float  # Hz, nominal rate of raw-imu samples
    health_period: float = 2.0


class Wt901Decoder:
    """WT901 bytes → attitudes (angle packets only)."""

    def __init__(self, counters: Counters) -> None:
        self._framer = Wt901Framer()
        self._counters = counters

    def feed(self, data: bytes) -> list[Attitude]:
        packets = self._framer.feed(data)
        self._counters.merge(self._framer.counters, counts=("packets",))
        return [wt901_attitude(p) for p in packets if p.kind == WT901_ANGLE]

    def reset(self) -> None:
        """Nothing to start over: the WT901 fuses on the sensor, each packet stands alone."""


class RawImuDecoder:
    """Raw IMU text lines → attitudes fused by the AHRS (none until it has converged)."""

    def __init__(self, counters: Counters, rate: float) -> None:
        self._lines = LineFramer()
        self._fusion = RawImuFusion(sample_rate=rate)
        self._counters = counters

    def feed(self, data: bytes) -> list[Attitude]:
        attitudes = []
        for line in self._lines.feed(data):
            try:
                sample = parse_raw_imu_line(line)
            except ImuFormatError as exc:
                self._counters.drop("malformed_line", str(exc))
                continue
            if sample is None:
                continue
            attitude = self._fusion.update(sample)
            if self._fusion.converged:
                attitudes.append(attitude)
            else:
                self._counters.add("ahrs_startup")
        self._counters.merge(self._lines.counters, counts=("lines",))
        return attitudes

    def reset(self) -> None:
        """Start the AHRS over, after it produced an attitude that is not a valid sample."""
        self._fusion.reset()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--node", required=True, metavar="NAME",
                        help="the mobile node (site file `mobile_nodes`) this IMU is mounted on; "
                             "also the instance name")
    parser.add_argument("--port", required=True, metavar="URL",
                        help="pyserial URL of the IMU (device path, socket://HOST:PORT, loop://)")
    parser.add_argument("--format", choices=["wt901", "raw-imu"], default="wt901",
                        help="the IMU's output format (default: %(default)s)")
    parser.add_argument("--baudrate", type=int, default=None,
                        help="serial speed (default: 9600 for wt901, the sensor's factory "
                             "setting; 115200 for raw-imu)")
    parser.add_argument("--yaw-offset", type=float, default=0.0, metavar="DEGREES",
                        help="site-frame yaw at which the sensor reads 0, added to every yaw "
                             "(default: %(default)s)")
    parser.add_argument("--raw-rate", type=float, default=50.0, metavar="HZ",
                        help="the raw IMU's output rate: it sets the length of the AHRS "
                             "start-up (3 s worth of samples) and the period used until the "
                             "lines' own timestamps give it (default: %(default)s)")
    add_service_arguments(parser)


def _positive(option: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{option} must be a positive number, not {value}")
    return value


def build_config(args: argparse.Namespace) -> AttitudeConfig:
    _positive("--raw-rate", args.raw_rate)
    _positive("--health-period", args.health_period)
    if not math.isfinite(args.yaw_offset):
        raise ConfigError(f"--yaw-offset must be a finite number of degrees, not {args.yaw_offset}")
    if args.baudrate is not None and args.baudrate <= 0:
        raise ConfigError(f"--baudrate must be positive, not {args.baudrate}")
    site: Site = load_site(args.site_config)
    formation = site.formation_of_node.get(args.node)
    if formation is None:
        raise ConfigError(f"{args.site_config}: node {args.node!r} (--node) is not one of "
                          "`$.mobile_nodes` in a formation")
    return AttitudeConfig(
        zenoh=zenoh_settings(args), site=site.site, formation=formation.name, node=args.node,
        port=args.port, format=args.format,
        baudrate=args.baudrate or DEFAULT_BAUDRATE[args.format],
        yaw_offset=math.radians(args.yaw_offset), raw_rate=args.raw_rate,
        health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def _wrap(angle: float) -> float:
    return math.remainder(angle, 2.0 * math.pi)


def encoded_samples(config: AttitudeConfig, decoder: Wt901Decoder | RawImuDecoder, data: bytes,
                    t_ns: int, counters: Counters) -> list[bytes]:
    """The AttitudeSample payloads of the bytes `data` read at `t_ns`. An attitude that is not a
    valid sample (NaN from a diverged AHRS) is dropped, counted and logged once, and the decoder
    starts over, so one bad sample never ends the service."""
    payloads = []
    for attitude in decoder.feed(data):
        try:
            payloads.append(encode(AttitudeSample(
                t_ns=t_ns, formation=config.formation, node=config.node,
                roll=attitude.roll, pitch=attitude.pitch,
                yaw=_wrap(attitude.yaw + config.yaw_offset))))
        except MessageError as exc:
            counters.drop("invalid_attitude", str(exc))
            decoder.reset()
            break  # the rest of this read came from the same diverged fusion
    return payloads


def main(config: AttitudeConfig) -> int:
    counters = Counters(["published"])
    decoder = (Wt901Decoder(counters) if config.format == "wt901"
               else RawImuDecoder(counters, config.raw_rate))
    with ServiceRuntime(config.zenoh, config.site, SERVICE, config.node, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        publisher = runtime.session.declare_publisher(
            keys.attitude(config.site, config.formation, config.node))
        port = ReconnectingSerial(config.port, baudrate=config.baudrate, counters=counters,
                                  stop=runtime.shutdown.event)
        try:
            while not runtime.stopping:
                data = port.read()
                if data:
                    for payload in encoded_samples(config, decoder, data, now_ns(), counters):
                        publisher.put(payload)
                        counters.add("published")
                runtime.tick()
        finally:
            port.close()
    return 0
