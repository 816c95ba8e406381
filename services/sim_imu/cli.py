"""Simulated IMU of one mobile node: its formation's true attitude as real sensor output.

Formats:
  wt901    WitMotion WT901 packets at --rate: acceleration (0x51), angular rate (0x52) and angle
           (0x53), as the sensor streams them by default;
  raw-imu  text lines `t_ms,ax,ay,az,gx,gy,gz,mx,my,mz` synthesised from the attitude (gravity
           and a magnetic field pointing to the site's +x, dip 60°, seen in the body frame; the
           angular rate between consecutive samples, saturating at ±2000 °/s like a real gyro).

The attitude follows the same walk as `cofuse sim-coordinator` (shared/live_sim.py): give both
the same --scenario, --site-config, --formations, --period and --epoch. At each turn-round the
walk's heading flips by 180° in one step; a raw-imu AHRS takes a few seconds to settle after that.
--port takes `pty:LINK`, `socket://HOST:PORT` (served) or a pyserial URL, as the coordinator
simulator does.

example:
  cofuse sim-imu --node mn1a --scenario paper-2d --port pty:/tmp/cofuse/imu-mn1a --site-config configs/site.toml
"""

from __future__ import annotations

import argparse
import logging
import math
import zlib

import msgspec
import numpy as np
from cofuse.shared.config import ConfigError
from cofuse.shared.imu_formats import (
    Attitude,
    RawImuSample,
    encode_wt901_acceleration,
    encode_wt901_angle,
    encode_wt901_angular_rate,
    format_raw_imu_line,
)
from cofuse.shared.live_sim import (
    DEFAULT_PERIOD_S,
    NS,
    AttitudeWalk,
    FormationWalk,
    site_scenario,
)
from cofuse.shared.scenarios import BUILTIN_SCENARIOS, ScenarioError, load_scenario
from cofuse.shared.serial_io import (
    SimulatedPort,
    check_simulated_port,
    open_simulated_port,
)
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    now_ns,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import load_site
from scipy.spatial.transform import Rotation

log = logging.getLogger("cofuse.sim-imu")

SERVICE = "sim-imu"
GYRO_RANGE_DPS = 2000.0
MAGNETIC_FIELD_UT = 50.0
MAGNETIC_DIP = math.radians(60.0)


class SimImuConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: str
    node: str
    port: str
    format: str
    rate: float
    noise_deg: float
    seed: int
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--node", required=True, metavar="NAME",
                        help="the mobile node whose IMU this simulates (site file `mobile_nodes`)")
    parser.add_argument("--port", required=True, metavar="SPEC",
                        help="where to write: pty:LINK, socket://HOST:PORT (served), or a "
                             "pyserial URL")
    parser.add_argument("--format", choices=["wt901", "raw-imu"], default="wt901",
                        help="sensor output format (default: %(default)s)")
    parser.add_argument("--scenario", required=True,
                        help=f"scenario the formations walk ({', '.join(BUILTIN_SCENARIOS)}, a "
                             "name from configs/scenarios/ or a TOML file)")
    parser.add_argument("--formations", type=int, default=None, metavar="K",
                        help="number of simulated formations, as given to sim-coordinator "
                             "(default: all of the site file's)")
    parser.add_argument("--period", type=float, default=DEFAULT_PERIOD_S, metavar="SECONDS",
                        help="beacon period, as given to sim-coordinator (default: %(default)s)")
    parser.add_argument("--epoch", type=float, default=0.0, metavar="UNIX_SECONDS",
                        help="as given to sim-coordinator (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=50.0, metavar="HZ",
                        help="IMU output rate (default: %(default)s)")
    parser.add_argument("--noise-deg", type=float, default=0.1, metavar="DEGREES",
                        help="standard deviation of the angle noise (wt901) or of the gyro noise "
                             "in °/s (raw-imu) (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    add_service_arguments(parser)


def build(args: argparse.Namespace) -> tuple[SimImuConfig, AttitudeWalk]:
    site = load_site(args.site_config)
    formation = site.formation_of_node.get(args.node)
    if formation is None:
        raise ConfigError(f"{args.site_config}: node {args.node!r} (--node) is not one of "
                          "`$.mobile_nodes` in a formation")
    count = len(site.formations) if args.formations is None else args.formations
    index = site.formations.index(formation)
    if not index < count <= len(site.formations):
        raise ConfigError(f"{args.site_config}: {args.node!r} is in formation {index + 1} of "
                          f"`$.formations`, which is not among the {count} simulated")
    if not (args.rate > 0 and args.period > 0 and args.noise_deg >= 0):
        raise ConfigError("--rate and --period must be positive and --noise-deg >= 0")
    try:
        walk = FormationWalk(site_scenario(load_scenario(args.scenario), site, formation),
                             period_ns=round(args.period * NS), index=index, count=count,
                             epoch_ns=round(args.epoch * NS))
    except ScenarioError as error:
        raise ConfigError(f"scenario {args.scenario!r} with this site file: {error}") from None
    config = SimImuConfig(zenoh=zenoh_settings(args), site=site.site, node=args.node,
                          port=check_simulated_port(args.port), format=args.format, rate=args.rate,
                          noise_deg=args.noise_deg, seed=args.seed,
                          health_period=args.health_period)
    return config, AttitudeWalk(walk, args.rate)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build, lambda built: main(*built))


class Wt901Output:
    """The three packets a WT901 sends per sample."""

    def __init__(self, noise_rad: float, rng: np.random.Generator) -> None:
        self.noise_rad = noise_rad
        self.rng = rng
        self.previous: Rotation | None = None

    def sample(self, attitude: np.ndarray, period: float, _t_ms: float) -> bytes:
        rotation = Rotation.from_euler("ZYX", attitude[::-1])
        gravity = rotation.inv().apply([0.0, 0.0, 1.0])
        rate = _angular_rate(self.previous, rotation, period)
        self.previous = rotation
        noisy = attitude + self.rng.normal(0.0, self.noise_rad, 3)
        return (encode_wt901_acceleration(tuple(gravity))
                + encode_wt901_angular_rate(tuple(rate))
                + encode_wt901_angle(Attitude(*noisy)))


class RawImuOutput:
    """A raw accelerometer/gyro/magnetometer line per sample."""

    def __init__(self, gyro_noise_dps: float, rng: np.random.Generator) -> None:
        self.gyro_noise_dps = gyro_noise_dps
        self.rng = rng
        self.previous: Rotation | None = None
        self.field = MAGNETIC_FIELD_UT * np.array([math.cos(MAGNETIC_DIP), 0.0,
                                                   -math.sin(MAGNETIC_DIP)])

    def sample(self, attitude: np.ndarray, period: float, t_ms: float) -> bytes:
        rotation = Rotation.from_euler("ZYX", attitude[::-1])
        rate = _angular_rate(self.previous, rotation, period) + self.rng.normal(
            0.0, self.gyro_noise_dps, 3)
        self.previous = rotation
        to_body = rotation.inv()
        line = format_raw_imu_line(RawImuSample(
            t_ms, tuple(to_body.apply([0.0, 0.0, 1.0])), tuple(rate),
            tuple(to_body.apply(self.field))))
        return line.encode("ascii")


def _angular_rate(previous: Rotation | None, current: Rotation, period: float) -> np.ndarray:
    """Body-frame angular rate in °/s that turns `previous` into `current`, saturated."""
    if previous is None:
        return np.zeros(3)
    rate = np.degrees((previous.inv() * current).as_rotvec()) / period
    return np.clip(rate, -GYRO_RANGE_DPS, GYRO_RANGE_DPS)


def main(config: SimImuConfig, walk: AttitudeWalk) -> int:
    counters = Counters(["samples_written"])
    rng = np.random.default_rng([config.seed, zlib.crc32(config.node.encode())])
    output = (Wt901Output(math.radians(config.noise_deg), rng) if config.format == "wt901"
              else RawImuOutput(config.noise_deg, rng))
    try:
        port: SimulatedPort = open_simulated_port(config.port)
    except (OSError, ValueError) as error:
        log.error("cannot open %s: %s", config.port, error)
        return 1
    log.info("writing %s samples at %.0f Hz to %s", config.format, config.rate, port.description)
    period = 1.0 / config.rate
    try:
        with ServiceRuntime(config.zenoh, config.site, SERVICE, config.node, counters,
                            health_period=config.health_period) as runtime:
            if runtime.session is None:
                return 0
            started = now_ns()
            sample = 0
            while not runtime.stopping:
                t_ns = started + sample * walk.sample_ns
                if runtime.wait(max(0.0, (t_ns - now_ns()) / NS)):
                    break
                late = (now_ns() - t_ns) // walk.sample_ns
                if late > 0:
                    counters.drop("late_samples", "the simulator fell behind real time", n=late)
                    sample += late
                    continue
                data = output.sample(walk.at(t_ns), period, (t_ns - started) / 1e6)
                if port.write(data):
                    counters.add("samples_written")
                else:
                    counters.drop("samples_unread", "nobody is reading the port")
                sample += 1
                runtime.tick()
    finally:
        port.close()
    return 0
